"""``abcrl report DIR``: a text summary and pictures of a job written with ``--out DIR``.

posterior-marginals.png  each parameter: accepted θ against the prior's range and θ*
posterior-pairs.png      every pair of parameters: accepted θ
rounds.png               ε per round and the tickets it accepted (not under the nearest rule)
distances.png            the distance of every simulated ticket (lower bounds apart)
policy.png               the returned policy's greedy action over the state bounds
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from abcrl.diagnostics import summary_line, weighted_moments
from abcrl.experiments.plots import pyplot, save_png
from abcrl.files.outdir import policy_from_npz
from abcrl.policies import ForestGreedyPolicy, Policy
from abcrl.priors import prior_from_spec
from abcrl.sequential import (
    how_accepted,
    planned_label,
    pooled_line,
    posterior_shortfall,
    statistic_line,
)
from abcrl.tickets import round_epsilon


class ReportError(ValueError):
    """DIR is not a job written with --out."""


def _load(out: Path) -> tuple[dict, dict, dict, dict | None, dict]:
    if (out / "experiment.json").is_file() and not (out / "result.json").exists():
        raise ReportError(
            f"{out}: an experiment's folder (experiment.json): its table is summary.json "
            "(printed, with fig3-ENV.png, when the experiment ends; rerunning it with the same "
            "--out prints it again); report reads the --out folder of one solve, run or online"
        )
    try:
        result = json.loads((out / "result.json").read_text())
        run = json.loads((out / "run.json").read_text())
        with np.load(out / "posterior.npz", allow_pickle=False) as z:
            post = {k: z[k] for k in z.files}
        with np.load(out / "policy.npz", allow_pickle=False) as z:
            policy = {k: z[k] for k in z.files}
        tickets = None
        if (out / "tickets.npz").exists():
            with np.load(out / "tickets.npz", allow_pickle=False) as z:
                tickets = {k: z[k] for k in z.files}
    except FileNotFoundError as exc:
        raise ReportError(f"{out}: no {Path(exc.filename).name}; write one with --out") from None
    except (OSError, ValueError) as exc:
        raise ReportError(f"{out}: unreadable ({exc})") from None
    try:
        pol = policy_from_npz(policy)
    except ValueError as exc:  # a hand-edited folder
        raise ReportError(f"{out}: unreadable: {exc}") from None
    dims = len(run.get("state_names", ()))
    if pol.state_dim != dims:
        raise ReportError(
            f"{out}: policy.npz's policy reads {pol.state_dim} state variables; "
            f"run.json's simulator has {dims}"
        )
    return result, run, post, tickets, policy


def _policy_box(policy: Policy, arrays: dict) -> tuple[np.ndarray, np.ndarray]:
    """Where the policy map is drawn: the basis's or grid's box, or, for trees, the span of
    their splits on each state variable (where the policy can change)."""
    if not isinstance(policy, ForestGreedyPolicy):
        return arrays["low"], arrays["high"]
    nodes = policy.forest.nodes
    low, high = np.full(policy.state_dim, -1.0), np.full(policy.state_dim, 1.0)
    for d in range(policy.state_dim):
        splits = nodes[nodes[:, 0] == d, 1]
        if splits.size and splits.max() > splits.min():
            pad = 0.05 * (splits.max() - splits.min())
            low[d], high[d] = splits.min() - pad, splits.max() + pad
        elif splits.size:
            low[d], high[d] = splits[0] - 1.0, splits[0] + 1.0
    return low, high


def summary(out: str | Path) -> str:
    result, run, post, tickets, _ = _load(Path(out))
    names, star = run["param_names"], run["theta_star"]
    theta = post["theta"]
    lines = [
        f"{out}: {run['name']}"
        + (f" ({run['simulator']})" if run["simulator"] != run["name"] else "")
        + f", seed {result['seed']}, "
        f"N_dat {result['n_dat']}, statistic {statistic_line(result)}, "
        f"engine {result.get('settings', {}).get('engine', 'reference')}",
        f"  accepted ticket {how_accepted(result)}",
        f"  posterior sample: {theta.shape[0]} accepted θ",
    ]
    if note := posterior_shortfall(result):
        lines.append(f"  {note}")
    if "diagnostics" in result:
        lines.append(f"  diagnostics: {summary_line(result['diagnostics'])}")
        lines += [f"  warning: {w}" for w in result["diagnostics"]["warnings"]]
    per = result.get("diagnostics", {}).get("parameters", {})
    w = result.get("posterior", {}).get("weight")  # ABC-SMC's sample is weighted
    means, sds = weighted_moments(theta, None if w is None else np.asarray(w, np.float64))
    for j, n in enumerate(names):
        prior_sd = per.get(n, {}).get("prior_sd")
        against = f" (prior sd {prior_sd:.3g})" if isinstance(prior_sd, float) else ""
        lines.append(
            f"    {n:10s} mean {means[j]:<10.4g} sd {sds[j]:<10.3g}{against} θ* {star[j]:g}"
        )
    if tickets is not None:
        done = tickets["complete"]
        which = "of the last generation" if "smc" in result else "kept"
        lines.append(
            f"  tickets {which}: {tickets['ticket'].size}, of which {int((~done).sum())} "
            "stopped early (rejected for certain)"
        )
    if "plan_models" in result:
        lines.append(f"  planned in {pooled_line(result['plan_models'])}")
    v = result["values"]
    lines.append(
        f"  values: {planned_label(result)} {v['abc_lspi']:.3f}, LSPI {v['lspi']:.3f}, "
        f"random {v['random']:.3f}"
    )
    return "\n".join(lines)


def _plt():
    try:
        return pyplot()
    except RuntimeError as exc:  # matplotlib missing: a usage problem, exit 2
        raise ReportError(str(exc)) from None


def check_plotting() -> None:
    """ReportError (one line: how to install it) unless matplotlib can draw here."""
    _plt()


def _save(fig, path: Path) -> None:
    save_png(fig, path, dpi=110)


def _axes(names: list[str], axes: tuple[str, ...] | None) -> tuple[int, int]:
    """Indices of the policy map's two state variables (default: the first two)."""
    if axes is None:
        return 0, 1
    if len(axes) != 2 or len(set(axes)) != 2 or not set(axes) <= set(names):
        raise ReportError(
            f"--axes {','.join(axes)!r}: give two different state variables of "
            f"{', '.join(names)}, as X,Y"
        )
    return names.index(axes[0]), names.index(axes[1])


def check_axes(out: str | Path, map_axes: tuple[str, ...] | None) -> None:
    """ReportError unless ``map_axes`` names two of DIR's state variables (before any output)."""
    state_names = list(_load(Path(out))[1]["state_names"])
    if len(state_names) > 1:
        _axes(state_names, map_axes)


def plots(out: str | Path, map_axes: tuple[str, ...] | None = None) -> list[Path]:
    """DIR's figures written as DIR/NAME.png; the paths."""
    out = Path(out)
    written = []
    for name, fig in figures(_load(out), map_axes).items():
        _save(fig, out / f"{name}.png")
        _plt().close(fig)
        written.append(out / f"{name}.png")
    return written


def figures(loaded: tuple, map_axes: tuple[str, ...] | None = None) -> dict[str, Any]:
    """A folder's figures (what :func:`_load` read) as matplotlib figures, by name:
    posterior-marginals, posterior-pairs (θ of 2+ dimensions), rounds (ε doubling),
    distances (with the tickets) and policy."""
    result, run, post, tickets, policy = loaded
    # The policy map's two state variables, chosen before any drawing (a bad name exits 2).
    state_names = list(run["state_names"])
    x, y = (0, 0) if len(state_names) == 1 else _axes(state_names, map_axes)
    plt = _plt()
    names, star = run["param_names"], np.array(run["theta_star"])
    theta = post["theta"]
    prior = prior_from_spec(run["prior"])
    draws = prior.sample(np.random.default_rng(0), 4000)
    # Axes span the prior (its central 99 %, θ* and the sample included): the
    # picture is how far the data moved us from it.
    span = np.vstack([np.quantile(draws, [0.005, 0.995], axis=0), star, theta])
    lims = np.stack([span.min(axis=0), span.max(axis=0)], axis=1)
    made: dict[str, Any] = {}

    p = len(names)
    cols = min(p, 3)
    rows = -(-p // cols)
    # At least 8 in wide: the title (left) and the legend (right) share the top line.
    fig, axes = plt.subplots(rows, cols, figsize=(max(4 * cols, 8), 3 * rows), squeeze=False)
    for j, name in enumerate(names):
        ax = axes[j // cols][j % cols]
        ax.hist(draws[:, j], bins=40, density=True, color="0.85", label="prior")
        ax.hist(theta[:, j], bins=max(5, min(20, int(theta.shape[0] ** 0.5) + 1)), density=True,
                alpha=0.7, label="accepted")  # fmt: skip
        ax.axvline(star[j], color="k", ls="--", label="θ*")
        ax.set_xlim(*lims[j])
        ax.set_title(name)
    for j in range(p, rows * cols):
        axes[j // cols][j % cols].axis("off")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper right", fontsize=8, ncols=3)
    fig.suptitle(f"{run['name']}: posterior sample ({theta.shape[0]}) against the prior",
                 x=0.02, ha="left")  # fmt: skip
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    made["posterior-marginals"] = fig

    if p >= 2:
        fig, axes = plt.subplots(p, p, figsize=(2.2 * p, 2.2 * p), squeeze=False)
        for i in range(p):
            for j in range(p):
                ax = axes[i][j]
                if i == j:
                    ax.hist(theta[:, i], bins=20, range=tuple(lims[i]), color="C0")
                    ax.axvline(star[i], color="k", ls="--")
                    ax.set_yticks([])
                else:
                    ax.scatter(theta[:, j], theta[:, i], s=6, color="C0")
                    ax.scatter([star[j]], [star[i]], marker="x", color="k")
                    ax.set_ylim(*lims[i])
                ax.set_xlim(*lims[j])
                ax.set_xlabel(names[j], fontsize=8)
                ax.set_ylabel(names[i] if i != j else "", fontsize=8)
                ax.tick_params(labelsize=6)
        fig.suptitle("accepted θ, pairwise (× θ*; axes span the prior)", fontsize=9)
        fig.tight_layout()
        made["posterior-pairs"] = fig

    nearest = bool(result["settings"]["abc"].get("nearest"))
    # The nearest rule has one level, no doubling; ABC-SMC's generations are not rounds.
    if tickets is not None and not nearest and "smc" not in result:
        n_sam = run["n_sam"]
        r = tickets["ticket"] // n_sam
        rounds = np.arange(r.max() + 1)
        eps = round_epsilon(run["epsilon0"], rounds)
        accepted = [int(np.sum((r == k) & (tickets["distance"] < eps[k]))) for k in rounds]
        from matplotlib.ticker import MaxNLocator

        fig, ax = plt.subplots(figsize=(6, 3.5))
        bars = ax.bar(rounds, accepted, width=0.6, color="C0", label="accepted tickets (bars)")
        ax.set_xlim(-0.75, rounds[-1] + 0.75)
        ax.set_xlabel("round")
        ax.set_xticks(rounds if rounds.size <= 20 else rounds[:: -(-rounds.size // 20)])
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("accepted tickets")
        ax2 = ax.twinx()
        (line,) = ax2.plot(rounds, eps, "k.-", label="ε of the round (line)")
        ax2.set_yscale("log")
        ax2.set_ylabel("ε")
        ax.legend([bars, line], [bars.get_label(), line.get_label()], fontsize=8, loc="upper left")
        ax.set_title(f"{n_sam} draws per round; ε doubles after a round that accepts nothing",
                     fontsize=9)  # fmt: skip
        fig.tight_layout()
        made["rounds"] = fig

    if tickets is not None:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        done = tickets["complete"]
        d = tickets["distance"]
        edges = np.histogram_bin_edges(d, bins=50)  # one set of bins for both groups
        ax.hist(d[done], bins=edges, color="C0", label="simulated to the end")
        if (~done).any():
            ax.hist(d[~done], bins=edges, color="0.7", alpha=0.7,
                    label="stopped early (lower bounds)")  # fmt: skip
        ax.axvline(result["epsilon"], color="k", ls="--", label="accepting ε")
        ax.set_xlabel("distance")
        ax.set_ylabel("tickets")
        ax.legend(fontsize=8)
        fig.tight_layout()
        made["distances"] = fig

    pol = policy_from_npz(policy)  # _load made sure it is one
    low, high = _policy_box(pol, policy)
    fig, ax = plt.subplots(figsize=(5, 4))
    if low.size == 1:
        xs = np.linspace(low[0], high[0], 400)[:, None]
        ax.plot(xs[:, 0], pol.act(xs, np.zeros((400, 0))), drawstyle="steps-mid")
        ax.set_xlabel(state_names[0])
        ax.set_ylabel("greedy action")
        ax.set_yticks(range(pol.n_actions))
    else:
        g = 200
        a, b = np.meshgrid(np.linspace(low[x], high[x], g), np.linspace(low[y], high[y], g))
        states = np.tile((low + high) / 2, (g * g, 1))  # the others at mid-box
        states[:, x], states[:, y] = a.ravel(), b.ravel()
        acts = pol.act(states, np.zeros((states.shape[0], 0))).reshape(g, g)
        n = pol.n_actions
        im = ax.imshow(acts, origin="lower", aspect="auto", vmin=-0.5, vmax=n - 0.5,
                       extent=(low[x], high[x], low[y], high[y]),
                       cmap=plt.get_cmap("viridis", n))  # fmt: skip
        fig.colorbar(im, ax=ax, label="greedy action", ticks=range(n))
        ax.set_xlabel(state_names[x])
        ax.set_ylabel(state_names[y])
    held = [
        f"{n} = {(lo + hi) / 2:.3g}"
        for k, (n, lo, hi) in enumerate(zip(state_names, low, high, strict=True))
        if k not in (x, y)
    ]
    ax.set_title("returned policy" + (f" ({', '.join(held)})" if held else ""), fontsize=9)
    fig.tight_layout()
    made["policy"] = fig
    return made
