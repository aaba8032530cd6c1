"""Figures (matplotlib, an optional extra: ``pip install abcrl[plot]``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from abcrl.experiments.paper import FIG3, N_DAT
from abcrl.files.atomic import atomic_path

_LABEL = {"abc_lspi": "ABC-LSPI", "lspi": "LSPI", "random": "random policy"}
_COLOUR = {"abc_lspi": "tab:blue", "lspi": "tab:red", "random": "0.5"}
_TITLE = {"mountain-car": "Mountain car", "pendulum": "Pendulum"}


def save_png(fig, path: Path, dpi: int = 120) -> None:
    """A figure as a PNG, written whole or not at all."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")


def pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError(
            "plots need matplotlib: pip install matplotlib (in a checkout: pip install -e "
            "'.[plot]'; from the package index: pip install 'abcrl[plot]')"
        ) from None
    return plt


def fig3(summary: list[dict], env: str, path: Path) -> None:
    """Our curves with 95 % bootstrap bands, the paper's digitised curves beside them."""
    plt = pyplot()
    rows = [r for r in summary if r["env"] == env]
    stats = sorted({r["statistic"] for r in rows})
    fig, axes = plt.subplots(
        1, len(stats), figsize=(6 * len(stats), 4.2), squeeze=False, sharey=True
    )
    for ax, stat in zip(axes[0], stats, strict=True):
        for method in ("abc_lspi", "lspi", "random"):
            pts = sorted(
                (r["n_dat"], r["mean"], r["ci_low"], r["ci_high"])
                for r in rows
                if r["statistic"] == stat and r["method"] == method
            )
            if not pts:
                continue
            x, m, lo, hi = zip(*pts, strict=True)
            style = ":" if method == "random" else "-"
            ax.plot(
                x,
                m,
                style,
                color=_COLOUR[method],
                marker="o" if method != "random" else None,
                ms=3,
                label=f"{_LABEL[method]} (ours)",
            )
            ax.fill_between(x, lo, hi, color=_COLOUR[method], alpha=0.2, lw=0)
        for method, curve in FIG3.get(env, {}).items():
            ax.plot(
                N_DAT,
                curve,
                "--",
                color=_COLOUR[method],
                marker="x",
                ms=4,
                alpha=0.7,
                label=f"{_LABEL[method]} (paper)",
            )
        runs = max((r["runs"] for r in rows if r["statistic"] == stat), default=0)
        ax.set_xscale("log")
        ax.set_xlabel("observed episodes N_dat")
        ax.set_title(f"{_TITLE.get(env, env)} — statistic: {stat} ({runs} runs)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("expected utility in the real environment (γ = 0.99)")
    axes[0][-1].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)


def online(summary: dict, path: Path) -> None:
    """``abcrl online``'s figure: the deployed policy's value per round beside LSPI on the
    same log, and the posterior's sd per parameter per round (relative to round 1)."""
    plt = pyplot()
    rounds = summary["rounds"]
    r = [x["round"] for x in rounds]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    left.plot(r, [x["value"] for x in rounds], "-o", ms=3, label="deployed")
    left.plot(r, [x.get("planned", x["value"]) for x in rounds], "--", label="ABC-LSPI (Thompson)")
    left.plot(r, [x["lspi"] for x in rounds], "--", label="LSPI on the same log")
    left.plot(r, [x["realised"] for x in rounds], ":", label="realised (the round's episodes)")
    left.set(xlabel="round", ylabel="value in the real environment", title=summary["env"])
    left.legend(fontsize=8)
    sd = np.array([x["posterior"]["sd"] for x in rounds])
    scale = sd.max(axis=0)  # each parameter's largest sd over the rounds
    for i, name in enumerate(summary["params"]):
        right.plot(r, sd[:, i] / (scale[i] or 1.0), "-o", ms=3, label=name)
    right.set(xlabel="round", ylabel="posterior sd / its largest", ylim=(0, 1.05))
    right.legend(fontsize=8, ncol=2)
    for ax in (left, right):
        ax.xaxis.get_major_locator().set_params(integer=True)
    fig.tight_layout()
    save_png(fig, path)
    plt.close(fig)
