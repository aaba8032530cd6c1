"""Diagnostics: a result says when its statistic cannot tell models apart and which
parameters the data did not identify, the same whichever way it was computed."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from abcrl import envs
from abcrl.diagnostics import diagnose
from abcrl.rejection import AbcResult, AbcSettings
from abcrl.sequential import SolveSettings, solve
from abcrl.tickets import TicketResults

ABCRL = [sys.executable, "-m", "abcrl"]
SMALL = dict(n_rol=100, eval_episodes=10)


def test_the_papers_statistic_on_the_readmes_job_is_said_not_to_discriminate():
    """Hoeffding's bound term (11.7) is wider than the utilities' spread: every draw passes."""
    result = solve(envs.make("pendulum"), SolveSettings(n_dat=100, statistic="hoeffding", **SMALL))
    d = result["diagnostics"]
    assert not d["discriminates"]
    assert d["draws"]["pass"] == d["draws"]["tickets"] == 100
    assert d["draws"]["bound"] > d["draws"]["spread"]
    assert d["warnings"][0].startswith("the statistic does not discriminate: 100 of the first 100")
    assert {p["verdict"] for p in d["parameters"].values()} == {"too few accepted"}
    assert {(p["posterior_sd"], p["ratio"]) for p in d["parameters"].values()} == {(None, None)}


def test_draws_that_early_rejection_stopped_are_looked_at_whole():
    """Mountain car's utility with early rejection (the default) stopped nearly all of its
    first 100 draws: their distances were only bounds, and the check saw none of them."""
    st = SolveSettings(n_dat=10, statistic="utility", seed=1, **SMALL)
    d = solve(envs.make("mountain-car"), st)["diagnostics"]["draws"]
    assert d["tickets"] == 100 and d["spread"] is not None and d["spread"] > 1
    whole = SolveSettings(n_dat=10, statistic="utility", seed=1,
                          abc=AbcSettings(early_rejection=False), **SMALL)  # fmt: skip
    assert solve(envs.make("mountain-car"), whole)["diagnostics"]["draws"] == d


def test_a_statistic_that_learns_says_which_parameters_it_identified():
    abc = AbcSettings(n_sam=500, accept=20, nearest=True, early_rejection=False)
    st = SolveSettings(n_dat=20, statistic="ends", abc=abc, **SMALL)
    d = solve(envs.make("mountain-car"), st)["diagnostics"]
    # The nearest rule keeps the 20 at or below ε, its largest kept distance: all 20 pass.
    assert d["discriminates"] and d["draws"]["tickets"] == 500 and d["draws"]["pass"] == 20
    verdicts = {n: p["verdict"] for n, p in d["parameters"].items()}
    for p in d["parameters"].values():
        assert p["ratio"] == p["posterior_sd"] / p["prior_sd"]
    loose = [n for n, v in verdicts.items() if v == "not identified"]
    assert loose and len(loose) < len(verdicts)  # 20 random-policy episodes: some, not all
    assert d["warnings"] == [
        f"not identified by the data: {', '.join(loose)} (posterior sd over 85 % of the "
        "prior's); more data, a statistic that sees them, or a policy that reaches where "
        "they matter may help"
    ]


def test_distances_that_are_all_the_same_do_not_discriminate():
    """MountainCar-v0's random episodes never reach the goal: every utility is −99.008."""
    sim = envs.make("mountain-car")
    n = 100
    first = TicketResults(
        np.arange(n), np.tile(sim.theta_star_array(), (n, 1)), np.full(n, -99.008),
        np.full(n, 1e-14),
    )  # fmt: skip
    accepted = AbcResult(0, sim.theta_star_array(), 1e-14, -99.008, 1e-15, 3, 300)
    d = diagnose(first, accepted, sim.default_prior(), sim.param_names, bound=0.0)
    assert not d["discriminates"]
    assert "the first 100 draws' distances are all 1e-14" in d["warnings"][0]
    # the advice names what would see more than the statistic already in use
    advice = {
        (stat, stride): diagnose(first, accepted, sim.default_prior(), sim.param_names,
                                 bound=0.0, statistic=stat, feature_stride=stride)["warnings"][0]
        for stat, stride in [("utility", 1), ("features", 1), ("features", 4), ("ends", 1)]
    }  # fmt: skip
    assert "Try --statistic features (or ends), more data" in advice["utility", 1]
    assert "Try --statistic ends, more data" in advice["features", 1]
    assert "Try a --feature-stride below 4, more data" in advice["features", 4]
    assert "Try more data, or a logging policy" in advice["ends", 1]


def test_solve_prints_the_warning_on_one_line_of_stderr():
    proc = subprocess.run(
        [*ABCRL, "solve", "--env", "pendulum", "--ndat", "100", "--statistic", "hoeffding",
         "--nrol", "100", "--eval-episodes", "10"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    warnings = [x for x in proc.stderr.splitlines() if x.startswith("warning: ")]
    assert len(warnings) == 1 and "does not discriminate" in warnings[0]
    assert "diagnostics              does NOT discriminate" in proc.stdout


def test_the_default_statistic_learns_on_the_readmes_first_job():
    """The README's first command (pendulum, N_dat 100, --nearest --accept 20) with the
    default statistic: it discriminates, and some parameter's posterior sd is below the
    prior's (with the paper's hoeffding, above, every draw passes)."""
    abc = AbcSettings(nearest=True, accept=20)
    result = solve(envs.make("pendulum"), SolveSettings(n_dat=100, abc=abc, **SMALL))
    assert result["statistic"] == SolveSettings().statistic == "features"
    d = result["diagnostics"]
    assert d["discriminates"] and not any("discriminate" in w for w in d["warnings"])
    ratios = [p["ratio"] for p in d["parameters"].values()]
    assert min(ratios) < 0.85, ratios


def test_a_parameter_the_prior_pins_is_said_to_be_fixed_by_it_not_identified():
    """A prior narrower than rounding makes posterior sd / prior sd noise."""
    from abcrl.priors import BoxUniform

    sim = envs.make("pendulum")
    star = sim.theta_star_array()
    low, high = star * 0.5, star * 1.5
    low[0], high[0] = 2.0, 2.0 * (1 + 1e-14)
    prior = BoxUniform(low, high, names=sim.param_names)
    settings = SolveSettings(n_dat=20, statistic="utility", **SMALL)
    parameters = solve(sim, settings, prior)["diagnostics"]["parameters"]
    assert parameters["m"]["verdict"] == "fixed by the prior"
    assert parameters["m"]["ratio"] is None
