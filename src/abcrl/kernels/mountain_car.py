"""Mountain car in the fast engine: abcrl.envs.mountain_car's dynamics, cos from
abcrl.kernels.trig, random logged policies drawn in the kernel."""

from __future__ import annotations

import numpy as np

from abcrl.kernels.counter import uniforms
from abcrl.kernels.episode import account, random_push
from abcrl.kernels.features import accumulate_block, accumulate_numpy
from abcrl.kernels.jit import inline, kernel, select
from abcrl.kernels.trig import cos

#: Rows a compiled kernel steps together before moving on (they stay in L1).
BLOCK = 256


@inline
def reset(u_x, u_v, theta):
    """The start state, uniform over the model's box, from two uniforms."""
    x_max, x_min, v_max, v_min = theta[0], theta[1], theta[2], theta[3]
    return x_min + (x_max - x_min) * u_x, v_min + (v_max - v_min) * u_v


@inline
def step(x, v, push, u, x_max, x_min, v_max, v_min, accel, gravity, noise):
    """(x', v', reward, goal) after ``push`` ∈ {−1, 0, 1} with the noise uniform ``u``."""
    c = cos(x)
    cos3x = (c * c * 4.0 - 3.0) * c  # cos 3x = cos x (4 cos² x − 3)
    v_new = (push + (u * 2.0 - 1.0) * noise) * accel + v - cos3x * gravity
    v_new = np.maximum(np.minimum(v_new, v_max), v_min)
    x_new = x + v_new
    inside = x_new >= x_min  # the wall stops the car
    x_new = np.maximum(x_new, x_min)
    v_new = v_new * inside
    goal = x_new >= x_max
    x_new = np.minimum(x_new, x_max)
    return x_new, v_new, goal - 1.0, goal


@inline
def advance(
    x, v, ret, steps, live, ended, hi, lo, salt, disc, n_actions,
    x_max, x_min, v_max, v_min, accel, gravity, noise,
):  # fmt: skip
    """One step of a row (or of arrays of rows); a finished row keeps its numbers."""
    u_act, u_noise = uniforms(hi, lo, salt)
    xn, vn, r, goal = step(
        x, v, random_push(u_act, n_actions), u_noise, x_max, x_min, v_max, v_min, accel,
        gravity, noise,
    )  # fmt: skip
    ret, steps, ended, still = account(ret, steps, live, ended, disc, r, goal)
    return select(live, xn, x), select(live, vn, v), ret, steps, ended, still


def chunk_numpy(state, ret, steps, live, ended, hi, lo, salts, discs, theta, n_actions, feat):
    """Advance every row ``len(discs)`` steps (step t with ``salts[t]``), in place; with
    features (``feat`` = (sums, weights, centres, 1/β), sums of shape (F > 0, n)) add
    each live row's weighted ψ of the state a step starts from to its sums."""
    th = tuple(theta)
    sums, fw, centres, inv_beta = feat
    for t in range(discs.size):
        if sums.shape[0] and fw[t] != 0.0:  # 0 between a feature stride's steps
            accumulate_numpy(sums, state[0], state[1], live, fw[t], centres, inv_beta)
        out = advance(
            state[0], state[1], ret, steps, live, ended, hi, lo, salts[t], discs[t], n_actions,
            *th,
        )  # fmt: skip
        state[0], state[1], ret[:], steps[:], ended[:], live[:] = out


def _chunk(state, ret, steps, live, ended, hi, lo, salts, discs, theta, n_actions, feat):
    """chunk_numpy compiled: blocks of rows in lockstep, the same numbers.

    A block works on slices, in loops from 0, with each step's salt and discount read
    before the loop over rows, four steps of a row at a time (one at a time when a
    feature's sum comes between, as at every step with a feature stride of 1, and for a
    chunk's last steps short of four: the horizon's 459 = 28 · 16 + 11 leaves 11): the
    form LLVM vectorises and keeps in registers (otherwise it cannot prove the stores
    independent of the loads and stays scalar, at a third of the speed).
    """
    n = ret.size
    sums, fw, centres, inv_beta = feat
    f0, f1 = np.empty((centres.shape[1], BLOCK)), np.empty((centres.shape[1], BLOCK))
    for b in range(0, n, BLOCK):
        e = min(n, b + BLOCK)
        x, v, r, k = state[0, b:e], state[1, b:e], ret[b:e], steps[b:e]
        lv, en, h, lw = live[b:e], ended[b:e], hi[b:e], lo[b:e]
        t0, t1, t2, t3 = theta[0, b:e], theta[1, b:e], theta[2, b:e], theta[3, b:e]
        t4, t5, t6 = theta[4, b:e], theta[5, b:e], theta[6, b:e]
        t = 0
        while t < discs.size:
            if sums.shape[0] and fw[t] != 0.0:  # the ψ sums of the state the step starts from
                accumulate_block(sums, x, v, lv, fw[t], centres, inv_beta, f0, f1, b, e - b)
            if t + 4 <= discs.size and (
                not sums.shape[0] or (fw[t + 1] == 0.0 and fw[t + 2] == 0.0 and fw[t + 3] == 0.0)
            ):  # four steps, no stores between (none of them takes ψ)
                s0, s1, s2, s3 = salts[t], salts[t + 1], salts[t + 2], salts[t + 3]
                d0, d1, d2, d3 = discs[t], discs[t + 1], discs[t + 2], discs[t + 3]
                for i in range(e - b):
                    a0, a1, a2, a3, a4, a5, a6 = t0[i], t1[i], t2[i], t3[i], t4[i], t5[i], t6[i]
                    hh, ll = h[i], lw[i]
                    xi, vi, ri, ki, ei, li = advance(
                        x[i], v[i], r[i], k[i], lv[i], en[i], hh, ll, s0, d0, n_actions,
                        a0, a1, a2, a3, a4, a5, a6,
                    )  # fmt: skip
                    xi, vi, ri, ki, ei, li = advance(
                        xi, vi, ri, ki, li, ei, hh, ll, s1, d1, n_actions,
                        a0, a1, a2, a3, a4, a5, a6,
                    )  # fmt: skip
                    xi, vi, ri, ki, ei, li = advance(
                        xi, vi, ri, ki, li, ei, hh, ll, s2, d2, n_actions,
                        a0, a1, a2, a3, a4, a5, a6,
                    )  # fmt: skip
                    x[i], v[i], r[i], k[i], en[i], lv[i] = advance(
                        xi, vi, ri, ki, li, ei, hh, ll, s3, d3, n_actions,
                        a0, a1, a2, a3, a4, a5, a6,
                    )  # fmt: skip
                t += 4
                continue
            s0, d0 = salts[t], discs[t]
            for i in range(e - b):
                x[i], v[i], r[i], k[i], en[i], lv[i] = advance(
                    x[i], v[i], r[i], k[i], lv[i], en[i], h[i], lw[i], s0, d0, n_actions,
                    t0[i], t1[i], t2[i], t3[i], t4[i], t5[i], t6[i],
                )  # fmt: skip
            t += 1


chunk_compiled = kernel(_chunk)
