"""Whether an ABC result learnt anything: the checks every result carries as ``diagnostics``.

An ABC answer can look like one and be a prior draw. Two ways it happens:

- **The statistic does not discriminate.** Every draw's distance is the same
  (a statistic the data cannot move: mountain car's random episodes that never
  reach the goal all score −99.008 under ``utility``), or most prior draws pass
  the accepting ε (the paper's Hoeffding bound term can be wider than the
  spread of the simulated utilities: then nearly any draw passes).
- **A parameter is not identified.** Its posterior sd is close to its prior sd:
  the accepted θ are spread over the prior in that coordinate.

The draws looked at are the job's first ones, the same for ``solve`` and a cluster
of any size (tickets are pure functions of the job and their number): the first
100 (or N_sam, if fewer) under ε doubling (a cluster coordinator simulates any it lacks), all N_sam
under the nearest rule. Each check that fires adds a line to ``warnings`` saying
what to try.

================  ==========================================================
field             meaning
================  ==========================================================
``draws``         the first draws looked at: how many; their distances' ``min``,
                  ``median`` and ``spread`` (90th − 10th percentile); how many
                  ``pass`` the accepting ε (each draw simulated to the end: one
                  that early rejection stopped is simulated again in full);
                  the statistic's ``bound`` term (Hoeffding's; 0 for the others)
``discriminates`` False when either condition above holds
``parameters``    per parameter: ``posterior_sd``, ``prior_sd``, their ``ratio``
                  (null with too few accepted θ)
                  and a ``verdict``: ``identified`` (≤ 0.5), ``weakly identified``
                  (≤ 0.85), ``not identified``, ``too few accepted`` (under 5 θ, or a weighted
                  ABC-SMC sample of effective size 1/Σw² under 5), or
                  ``fixed by the prior`` (a prior narrower than rounding: no ratio)
``warnings``      one line each, empty when all is well
================  ==========================================================
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from abcrl.priors import Prior
from abcrl.rejection import AbcResult
from abcrl.statistics import SUMMARY_STATISTICS
from abcrl.tickets import TicketJob, TicketResults, compute_tickets

#: The first draws looked at under ε doubling.
FIRST_DRAWS = 100
#: A share of prior draws passing the accepting ε at which the posterior is the prior.
MOST = 0.5
#: Accepted θ needed before a posterior sd says anything.
MIN_ACCEPTED = 5
IDENTIFIED, WEAKLY = 0.5, 0.85
_PRIOR_DRAWS = 4000


def first_draws(job: TicketJob, accepted: AbcResult, n: int) -> TicketResults:
    """Tickets [0, n), each simulated to the end: those ``accepted`` has whole, the others
    (missing, or stopped early, whose distance is only a bound) simulated here in full."""
    known = accepted.tickets if accepted.tickets is not None else accepted.posterior
    have = known.take(np.flatnonzero((known.ticket < n) & known.complete))
    missing = np.setdiff1d(np.arange(n), have.ticket)
    whole = replace(job, early_rejection=None)  # a ticket's full result is the same anywhere
    parts = [have]
    for run in np.split(missing, np.flatnonzero(np.diff(missing) > 1) + 1):
        if run.size:
            parts.append(compute_tickets(whole, int(run[0]), int(run[-1]) + 1))
    got = TicketResults.concat(parts)
    return got.take(np.argsort(got.ticket, kind="stable"))


def diagnose(
    first: TicketResults,
    accepted: AbcResult,
    prior: Prior,
    names: Sequence[str],
    *,
    bound: float,
    nearest: bool = False,
    weights: np.ndarray | None = None,
    statistic: str = "",
    feature_stride: int = 1,
) -> dict[str, Any]:
    """The result's ``diagnostics`` from the job's ``first`` draws (see the module docstring).

    A draw passes below ε, as ε doubling accepts; under the ``nearest`` rule at or below
    it, ε being the largest distance kept. ``weights``: the accepted sample's (ABC-SMC's),
    for its spread. ``statistic`` and ``feature_stride`` choose the advice a warning gives."""
    d = first.distance[first.complete & np.isfinite(first.distance)]
    spread = float(np.subtract(*np.percentile(d, [90, 10]))) if d.size >= 2 else float("nan")
    within = first.distance <= accepted.epsilon if nearest else first.distance < accepted.epsilon
    passing = int(np.count_nonzero(first.complete & within))
    why = _why_not(d, spread, passing, len(first), accepted.epsilon, bound)
    warnings: list[str] = []
    if why:
        if statistic not in SUMMARY_STATISTICS:
            sharper = "--statistic features (or ends), "
        elif feature_stride > 1:
            sharper = f"a --feature-stride below {feature_stride}, "
        else:
            sharper = "--statistic ends, " if statistic == "features" else ""
        warnings.append(
            f"the statistic does not discriminate: {why}, so the accepted θ are as good as "
            f"prior draws. Try {sharper}more data, or a logging policy that explores"
        )
    parameters = _parameters(accepted, prior, names, weights)
    loose = [n for n, p in parameters.items() if p["verdict"] == "not identified"]
    if loose and not why:
        warnings.append(
            f"not identified by the data: {', '.join(loose)} (posterior sd over {WEAKLY * 100:g} % "
            "of the prior's); more data, a statistic that sees them, or a policy that reaches "
            "where they matter may help"
        )
    return {
        "draws": {
            "tickets": len(first),
            "min": _number(d.min()) if d.size else None,
            "median": _number(np.median(d)) if d.size else None,
            "spread": _number(spread),
            "pass": passing,
            "bound": float(bound),
        },
        "discriminates": not why,
        "parameters": parameters,
        "warnings": warnings,
    }


def _why_not(
    d: np.ndarray, spread: float, passing: int, n: int, epsilon: float, bound: float
) -> str:
    """Why the statistic does not discriminate, or "" when it does."""
    if d.size >= 2:
        median = float(np.median(d))
        width = float(d.max() - d.min())
        if width <= 1e-9 * max(abs(median), 1e-300):
            return f"the first {d.size} draws' distances are all {median:.6g} (within {width:.2g})"
    if n and passing >= MOST * n:
        wider = (
            f"; the bound term {bound:.3g} is wider than their spread {spread:.3g}"
            if bound > 0 and np.isfinite(spread) and bound > spread
            else ""
        )
        return f"{passing} of the first {n} draws pass the accepting ε = {epsilon:g}{wider}"
    return ""


def weighted_moments(
    theta: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per column, the sample's mean and sd; weighted by ``weights`` (summing to 1) when
    given (ABC-SMC's sample)."""
    if weights is None:
        return theta.mean(axis=0), theta.std(axis=0)
    mean = weights @ theta
    return mean, np.sqrt(np.maximum(weights @ (theta - mean) ** 2, 0.0))


def _parameters(
    accepted: AbcResult, prior: Prior, names: Sequence[str], weights: np.ndarray | None
) -> dict[str, dict]:
    theta = accepted.posterior.theta
    draws = prior.sample(np.random.default_rng(0), _PRIOR_DRAWS)
    prior_sd = draws.std(axis=0)
    # A prior narrower than rounding pins the parameter: its sd ratio would be noise.
    pinned = prior_sd <= 1e-9 * np.maximum(np.abs(draws.mean(axis=0)), 1e-300)
    post_sd = weighted_moments(theta, weights)[1]
    # A weighted sample counts as its effective size, 1/Σw²: one heavy θ is one θ.
    size = theta.shape[0] if weights is None else 1.0 / float(np.sum(weights**2))
    out = {}
    for j, name in enumerate(names):
        ratio = float(post_sd[j] / prior_sd[j]) if prior_sd[j] > 0 else float("nan")
        if pinned[j]:
            ratio, verdict = float("nan"), "fixed by the prior"
        elif size < MIN_ACCEPTED:
            ratio, verdict = float("nan"), "too few accepted"
        elif ratio <= IDENTIFIED:
            verdict = "identified"
        elif ratio <= WEAKLY:
            verdict = "weakly identified"
        else:
            verdict = "not identified"
        out[name] = {
            "posterior_sd": _number(post_sd[j] if verdict != "too few accepted" else np.nan),
            "prior_sd": float(prior_sd[j]),
            "ratio": _number(ratio),
            "verdict": verdict,
        }
    return out


def _number(x: float) -> float | None:
    """A JSON number, or None for nan/inf (JSON has none)."""
    x = float(x)
    return x if np.isfinite(x) else None


def summary_line(diagnostics: dict[str, Any]) -> str:
    """"discriminates; identified: M, l; weakly identified: g; not identified: m" or so."""
    head = "discriminates" if diagnostics["discriminates"] else "does NOT discriminate"
    groups: dict[str, list[str]] = {}
    for name, p in diagnostics["parameters"].items():
        groups.setdefault(p["verdict"], []).append(name)
    order = ("identified", "weakly identified", "not identified", "too few accepted")
    order += ("fixed by the prior",)
    parts = [f"{v}: {', '.join(groups[v])}" for v in order if v in groups]
    return "; ".join([head, *parts])
