"""``abcrl report DIR`` of an ``abcrl online --out DIR`` folder: the rounds as text, and
online.png drawn again from online.json.

online.png   the deployed policy's value per round beside LSPI on the same log, and
             the posterior's sd per parameter per round
"""

from __future__ import annotations

import json
from pathlib import Path

from abcrl.experiments.plots import online as draw_online


class OnlineReportError(ValueError):
    """DIR's online.json cannot be read as a loop's summary."""


def is_online(out: str | Path) -> bool:
    """Whether DIR is an online loop's folder (online.json, no result.json)."""
    out = Path(out)
    return (out / "online.json").is_file() and not (out / "result.json").exists()


#: What every round of online.json must have for the summary and the picture.
ROUND_KEYS = ("round", "episodes", "epsilon", "value", "lspi", "realised", "posterior")


def _load(out: Path) -> dict:
    path = out / "online.json"
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise OnlineReportError(f"{path}: unreadable ({exc})") from None
    rounds = summary.get("rounds") if isinstance(summary, dict) else None
    if not isinstance(rounds, list) or not rounds or not all(isinstance(r, dict) for r in rounds):
        raise OnlineReportError(f"{path}: no rounds; is it what abcrl online --out writes?")
    missing = {k for k in ("env", "params", "theta_star") if k not in summary}
    missing |= {k for r in rounds for k in ROUND_KEYS if k not in r}
    if missing:
        raise OnlineReportError(f"{path}: no {', '.join(sorted(missing))} in it")
    return summary


def online_summary(out: str | Path) -> str:
    """Per round: the log's size, ε, the deployed policy's value beside LSPI's, and the
    realised return; then the last posterior against θ*."""
    s = _load(Path(out))
    try:
        return _summary(out, s)
    except (TypeError, ValueError, KeyError) as exc:  # a field of the wrong kind
        raise OnlineReportError(f"{Path(out) / 'online.json'}: {exc}") from None


def _summary(out: str | Path, s: dict) -> str:
    on = s.get("online", {})
    rounds = s["rounds"]
    names = s["params"]
    lines = [
        f"{out}: online loop of {s['env']}, seed {s.get('seed')}, {len(rounds)} of "
        f"{on.get('rounds', len(rounds))} rounds of {on.get('episodes', '?')} episodes "
        f"(deploy {on.get('deploy', 'planned')}, explore {on.get('explore', 0)})",
        "  round  episodes  epsilon    value  deployed   planned     lspi  realised  seconds",
    ]
    for r in rounds:
        eps = r["epsilon"]
        eps_text = f"{eps:8.4g}" if isinstance(eps, (int, float)) else f"{eps!s:>8s}"
        lines.append(
            f"  {r['round']:5d}  {r['episodes']:8d}  {eps_text}  {r['value']:7.2f}  "
            f"{r.get('deployed', 'abc_lspi'):>8s}  {r.get('planned', r['value']):8.2f}  "
            f"{r['lspi']:7.2f}  {r['realised']:8.2f}  {r.get('seconds', float('nan')):7.1f}"
        )
    last = rounds[-1]["posterior"]
    lines.append(f"  posterior after round {rounds[-1]['round']} ({last.get('size', '?')} θ):")
    for name, mean, sd, star in zip(names, last["mean"], last["sd"], s["theta_star"], strict=True):
        lines.append(f"    {name:10s} mean {mean:<10.4g} sd {sd:<10.3g} θ* {star:g}")
    if "regret" in rounds[-1]:
        lines.append(f"  cumulative regret {rounds[-1]['regret']:.2f}")
    return "\n".join(lines)


def online_plots(out: str | Path) -> list[Path]:
    """online.png, drawn again from online.json (RuntimeError without matplotlib)."""
    out = Path(out)
    path = out / "online.png"
    summary = _load(out)
    try:
        draw_online(summary, path)
    except RuntimeError as exc:  # matplotlib missing: a usage problem, exit 2 (as report's)
        raise OnlineReportError(str(exc)) from None
    except (TypeError, ValueError, KeyError) as exc:
        raise OnlineReportError(f"{out / 'online.json'}: {exc}") from None
    return [path]
