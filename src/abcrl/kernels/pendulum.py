"""The pendulum on a cart in the fast engine: abcrl.envs.pendulum's dynamics, sin and
cos from abcrl.kernels.trig, random logged policies drawn in the kernel.

A row's constants are worked out once, by numpy, for both kernels (:func:`columns`);
its Euler substeps run in lockstep with those of its block, a row that needs fewer
keeping its state through the rest.
"""

from __future__ import annotations

import numpy as np

from abcrl.envs.pendulum import _CONTROL_INTERVAL, _FORCE, _START_ANGLE, _START_VELOCITY
from abcrl.kernels.counter import uniforms
from abcrl.kernels.episode import account, random_push
from abcrl.kernels.features import accumulate_block, accumulate_numpy
from abcrl.kernels.jit import inline, kernel, select
from abcrl.kernels.trig import sin_cos

BLOCK = 256
_HALF_PI = 0.5 * np.pi

# The rows of columns(): g, noise, dt, α = 1/(m + M), α m l, (4/3) l, substeps
G, NOISE, DT, ALPHA, AML, FTL, SUBSTEPS = range(7)


def columns(theta: np.ndarray) -> np.ndarray:
    """(7, n) C-ordered: each row's constants, from θ (n, 6)."""
    m, cart, length, g, noise, dt = theta.T
    alpha = 1.0 / (m + cart)
    n_sub = np.maximum(1.0, np.rint(_CONTROL_INTERVAL / dt))
    return np.ascontiguousarray(
        np.stack([g, noise, dt, alpha, alpha * m * length, (4.0 / 3.0) * length, n_sub])
    )


@inline
def reset(u_phi, u_dphi, cols):
    return _START_ANGLE * (2.0 * u_phi - 1.0), _START_VELOCITY * (2.0 * u_dphi - 1.0)


@inline
def pushed(u_act, u_noise, n_actions, noise, alpha):
    """α·u: the force of the action and its noise, held for the control interval, × α."""
    return (random_push(u_act, n_actions) * _FORCE + noise * (2.0 * u_noise - 1.0)) * alpha


@inline
def substep(phi, dphi, alpha_force, g, dt, aml, ftl):
    """One forward-Euler substep of φ̈ = (g sin φ − ½ α m l φ̇² sin 2φ − α u cos φ)
    / ((4/3) l − α m l cos² φ)."""
    s, c = sin_cos(phi)
    num = g * s - aml * dphi * dphi * s * c
    num = num - alpha_force * c
    acc = num / (ftl - aml * c * c)
    return phi + dt * dphi, dphi + dt * acc


@inline
def settle(phi, ret, steps, live, ended, disc):
    """After a step's substeps: its reward, and whether the row has fallen."""
    fallen = np.abs(phi) > _HALF_PI
    return account(ret, steps, live, ended, disc, 1.0 - fallen, fallen)


def chunk_numpy(state, ret, steps, live, ended, hi, lo, salts, discs, cols, n_actions, feat):
    """Advance every row ``len(discs)`` steps (step t with ``salts[t]``), in place, with
    the features as abcrl.kernels.mountain_car.chunk_numpy adds them."""
    n_sub = cols[SUBSTEPS]
    sums, fw, centres, inv_beta = feat
    for t in range(discs.size):
        if sums.shape[0] and fw[t] != 0.0:  # 0 between a feature stride's steps
            accumulate_numpy(sums, state[0], state[1], live, fw[t], centres, inv_beta)
        u_act, u_noise = uniforms(hi, lo, salts[t])
        af = pushed(u_act, u_noise, n_actions, cols[NOISE], cols[ALPHA])
        phi, dphi = state[0].copy(), state[1].copy()
        for k in range(int(n_sub[live].max(initial=0))):
            p, d = substep(phi, dphi, af, cols[G], cols[DT], cols[AML], cols[FTL])
            on = live & (k < n_sub)
            phi, dphi = select(on, p, phi), select(on, d, dphi)
        state[0], state[1] = phi, dphi
        ret[:], steps[:], ended[:], live[:] = settle(phi, ret, steps, live, ended, discs[t])


def _chunk(state, ret, steps, live, ended, hi, lo, salts, discs, cols, n_actions, feat):
    """chunk_numpy compiled: blocks of rows in lockstep, the same numbers (slices and loops
    from 0, the form LLVM vectorises; see abcrl.kernels.mountain_car)."""
    n = ret.size
    af = np.empty(BLOCK)
    sums, fw, centres, inv_beta = feat
    f0, f1 = np.empty((centres.shape[1], BLOCK)), np.empty((centres.shape[1], BLOCK))
    for b in range(0, n, BLOCK):
        e = min(n, b + BLOCK)
        phi, dphi, r, k = state[0, b:e], state[1, b:e], ret[b:e], steps[b:e]
        lv, en = live[b:e], ended[b:e]
        h, lw = hi[b:e], lo[b:e]
        g, noise, dt, alpha = cols[G, b:e], cols[NOISE, b:e], cols[DT, b:e], cols[ALPHA, b:e]
        aml, ftl, n_sub = cols[AML, b:e], cols[FTL, b:e], cols[SUBSTEPS, b:e]
        f = af[: e - b]
        most = 0.0
        for i in range(e - b):
            most = max(most, n_sub[i])
        for t in range(discs.size):
            if sums.shape[0] and fw[t] != 0.0:
                accumulate_block(sums, phi, dphi, lv, fw[t], centres, inv_beta, f0, f1, b, e - b)
            salt, d = salts[t], discs[t]
            for i in range(e - b):
                u_act, u_noise = uniforms(h[i], lw[i], salt)
                f[i] = pushed(u_act, u_noise, n_actions, noise[i], alpha[i])
            for j in range(int(most)):
                for i in range(e - b):
                    p, q = substep(phi[i], dphi[i], f[i], g[i], dt[i], aml[i], ftl[i])
                    on = lv[i] & (j < n_sub[i])
                    phi[i], dphi[i] = select(on, p, phi[i]), select(on, q, dphi[i])
            for i in range(e - b):
                r[i], k[i], en[i], lv[i] = settle(phi[i], r[i], k[i], lv[i], en[i], d)


chunk_compiled = kernel(_chunk)
