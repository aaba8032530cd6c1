"""Markdown tables of an offline experiment's summary.json beside the paper (for docs/results.md).

python benchmarks/results_table.py docs/results/pendulum/summary.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def table(summary: list[dict]) -> str:
    lines = []
    for env in sorted({r["env"] for r in summary}):
        for stat in sorted({r["statistic"] for r in summary if r["env"] == env}):
            rows = {
                (r["n_dat"], r["method"]): r
                for r in summary
                if r["env"] == env and r["statistic"] == stat
            }
            runs = max(r["runs"] for r in rows.values())
            lines += [
                f"**{env}, statistic `{stat}`, {runs} runs** (mean [95 % bootstrap CI])",
                "",
                "| N_dat | ABC-LSPI | paper | LSPI | paper | random | s/run ABC-LSPI |",
                "|---:|---:|---:|---:|---:|---:|---:|",
            ]
            for n in sorted({k[0] for k in rows}):
                a, b, c = rows[(n, "abc_lspi")], rows[(n, "lspi")], rows[(n, "random")]

                def cell(r):
                    return f"{r['mean']:.1f} [{r['ci_low']:.1f}, {r['ci_high']:.1f}]"

                def paper(r):
                    return "" if r["paper"] is None else f"{r['paper']:.1f}"

                lines.append(
                    f"| {n} | {cell(a)} | {paper(a)} | {cell(b)} | {paper(b)} | "
                    f"{c['mean']:.1f} | {a['seconds_mean']:.2f} |"
                )
            lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    for path in sys.argv[1:]:
        print(table(json.loads(Path(path).read_text())))
