"""Fig. 2 of the paper: how well accepted models reproduce the logged policy's value.

One round of N_sam prior draws against N_dat observed pendulum episodes; for
each θ accepted at ε, the logged (random) policy's value as estimated in the
run (its N_trj episodes, Û_k) and with many more episodes (its "real" value
in μ_θ), beside the policy's value in the real environment.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from abcrl import envs
from abcrl.files.atomic import atomic_path
from abcrl.limits import check_judge_size
from abcrl.policies import RandomPolicy
from abcrl.rejection import AbcSettings, abc_rl_sample
from abcrl.rollout import episodes_in_model, simulate
from abcrl.seeding import Purpose, stream
from abcrl.sequential import SolveSettings, observe, ticket_job


def fig2_settings(
    *, n_dat: int, n_sam: int, epsilons: list[float], statistic: str, true_episodes: int, seed: int
) -> SolveSettings:
    """The run's settings, checked against abcrl.limits before any work (ValueError)."""
    # One round of N_sam draws judged at the largest ε: early rejection at that ε
    # keeps every draw a smaller ε would accept.
    abc = AbcSettings(n_sam=n_sam, epsilon=max(epsilons))
    settings = SolveSettings(n_dat=n_dat, seed=seed, statistic=statistic, abc=abc)
    check_judge_size("true_episodes × H", true_episodes, settings.horizon)
    return settings


def value_distribution(
    *,
    env: str,
    n_dat: int,
    n_sam: int,
    epsilons: list[float],
    statistic: str,
    true_episodes: int,
    seed: int,
    out: Path,
) -> dict:
    sim = envs.make(env)
    settings = fig2_settings(
        n_dat=n_dat, n_sam=n_sam, epsilons=epsilons, statistic=statistic,
        true_episodes=true_episodes, seed=seed,
    )  # fmt: skip
    data = observe(sim, n_dat, seed, horizon=settings.horizon, gamma=settings.gamma)
    job = ticket_job(sim, data, settings)
    real = episodes_in_model(
        sim,
        sim.theta_star_array(),
        true_episodes,
        RandomPolicy(3),
        stream(seed, Purpose.EVAL),
        horizon=settings.horizon,
        gamma=settings.gamma,
    ).utility.mean()
    out.mkdir(parents=True, exist_ok=True)
    rows, summary = (
        [],
        {
            "env": env,
            "n_dat": n_dat,
            "n_sam": n_sam,
            "statistic": statistic,
            "data_utility": job.data_utility,
            "real_value": float(real),
            "levels": [],
        },
    )
    # One round of draws, judged at each ε (the same prior draws for both panels).
    accepted, _ = abc_rl_sample(job, max(epsilons), 0, n_sam, block=250, first_only=False)
    true_vals = _true_values(sim, accepted.theta, accepted.ticket, true_episodes, seed, settings)
    for eps in epsilons:
        keep = accepted.distance < eps
        for k, th, est, tv in zip(
            accepted.ticket[keep],
            accepted.theta[keep],
            accepted.utility[keep],
            true_vals[keep],
            strict=True,
        ):
            rows.append(
                {
                    "epsilon": eps,
                    "ticket": int(k),
                    "value_run": float(est),
                    "value_true": float(tv),
                    **{f"theta_{n}": float(x) for n, x in zip(sim.param_names, th, strict=True)},
                }
            )
        summary["levels"].append(
            {
                "epsilon": eps,
                "accepted": int(keep.sum()),
                "mean_value_true": float(true_vals[keep].mean()) if keep.any() else None,
                "mean_value_run": float(accepted.utility[keep].mean()) if keep.any() else None,
            }
        )
    with atomic_path(out / "fig2.csv") as tmp, tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["epsilon"])
        w.writeheader()
        w.writerows(rows)
    return summary


def _true_values(sim, thetas, tickets, n: int, seed: int, settings, batch: int = 20) -> np.ndarray:
    """The logged policy's value in each μ_θ from n episodes, streams (seed, EVAL, ticket)."""
    out = np.empty(len(tickets))
    for i in range(0, len(tickets), batch):
        th, ks = thetas[i : i + batch], tickets[i : i + batch]
        rows = np.repeat(th, n, axis=0)
        streams = [stream(seed, Purpose.EVAL, 1 + int(k)) for k in ks]
        ep = simulate(
            sim, rows, RandomPolicy(3), streams, horizon=settings.horizon, gamma=settings.gamma
        )
        out[i : i + len(ks)] = ep.utility.reshape(len(ks), n).mean(axis=1)
    return out


def plot_fig2(out: Path, summary: dict) -> None:
    from abcrl.experiments.plots import pyplot, save_png

    plt = pyplot()
    with (out / "fig2.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    levels = summary["levels"]
    fig, axes = plt.subplots(1, len(levels), figsize=(5.5 * len(levels), 3.8), squeeze=False)
    allv = [float(r[k]) for r in rows for k in ("value_true", "value_run")] or [0.0, 1.0]
    bins = np.linspace(min(allv), max(allv), 40)
    for ax, lvl in zip(axes[0], levels, strict=True):
        sel = [r for r in rows if float(r["epsilon"]) == lvl["epsilon"]]
        true = [float(r["value_true"]) for r in sel]
        run = [float(r["value_run"]) for r in sel]
        ax.hist(
            true,
            bins=bins,
            histtype="step",
            color="k",
            lw=1.5,
            label=f"value with {summary.get('true_episodes', '10⁴')} episodes",
        )
        ax.hist(
            run,
            bins=bins,
            histtype="step",
            color="tab:blue",
            ls="-.",
            label="value estimated in the run (N_trj)",
        )
        ax.axvline(summary["real_value"], color="0.3", ls="--", label="real environment")
        if true:
            ax.plot(
                [np.mean(true)], [0], "x", color="tab:red", ms=10, mew=2, label="mean over accepted"
            )
        ax.set_title(f"ε = {lvl['epsilon']:g}: {lvl['accepted']} of {summary['n_sam']} accepted")
        ax.set_xlabel("value of the logged random policy")
    axes[0][0].set_ylabel("accepted samples")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(
        f"Pendulum value distribution (N_dat = {summary['n_dat']}, "
        f"statistic {summary['statistic']})",
        fontsize=10,
    )
    fig.tight_layout()
    save_png(fig, out / "fig2-value-distribution.png")
    plt.close(fig)
