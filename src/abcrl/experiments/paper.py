"""The paper's figures as numbers, for plots and tables (docs/results.md compares).

Fig. 3 read off the vector plots: mean discounted utility of the returned
policy in the real environment over 100 runs; read-off error about ±0.3.
"""

from __future__ import annotations

N_DAT = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)

FIG3: dict[str, dict[str, tuple[float, ...]]] = {
    "mountain-car": {
        "abc_lspi": (-70.3, -64.3, -56.3, -57.2, -50.1, -49.9, -50.4, -45.3, -45.5, -46.6),
        "lspi": (-75.5, -77.3, -70.4, -66.1, -59.4, -45.0, -41.0, -39.4, -38.3, -38.1),
    },
    "pendulum": {
        "abc_lspi": (8.0, 8.5, 10.9, 26.4, 53.8, 86.4, 97.3, 94.4, 97.5, 96.4),
        "lspi": (7.4, 7.5, 9.4, 11.5, 15.4, 24.7, 33.9, 37.8, 43.3, 35.6),
    },
}

#: CPU seconds per run reported by the paper (C++, 2013 hardware).
SECONDS = {"abc_lspi": (20.0, 40.0), "lspi": (0.05, 30.0)}


def paper_value(env: str, method: str, n_dat: int) -> float | None:
    curve = FIG3.get(env, {}).get(method)
    if curve is None or n_dat not in N_DAT:
        return None
    return curve[N_DAT.index(n_dat)]
