"""Honest inference: given the data and the prior, nothing abcrl infers depends on θ*.

θ* makes the data (and judges policies in the real environment); the bases of
the features statistic and of the LSPI baseline must come from the prior, not
from θ*'s state box.
"""

from __future__ import annotations

import numpy as np
import pytest

from abcrl import envs
from abcrl.planning import baseline
from abcrl.sequential import SolveSettings, observe, prior_basis, ticket_job


def _liar(name: str):
    """The same simulator, told a wrong θ* (every coordinate 10 % off)."""
    sim = envs.make(name)
    cls = type(sim)
    wrong = type(
        f"Wrong{cls.__name__}", (cls,), {"theta_star": tuple(1.1 * t for t in cls.theta_star)}
    )
    return sim, wrong()


@pytest.mark.parametrize("name", ["mountain-car", "pendulum"])
def test_the_features_summary_and_the_baseline_never_read_theta_star(name):
    sim, liar = _liar(name)
    settings = SolveSettings(n_dat=10, statistic="features", seed=11)
    data = observe(sim, 10, 11, horizon=settings.horizon, gamma=settings.gamma)
    prior = sim.default_prior()  # given explicitly: the liar's default prior would move too
    told, lied = (
        ticket_job(s, data, settings, prior) for s in (sim, liar)
    )
    assert np.array_equal(told.features.data, lied.features.data)
    assert np.array_equal(told.features.weights, lied.features.weights)
    bases = [prior_basis(s, prior, settings) for s in (sim, liar)]
    a, b = (
        baseline(s, data, basis, settings.lspi) for s, basis in zip((sim, liar), bases, strict=True)
    )
    assert np.array_equal(a.policy.weights, b.policy.weights)


def test_the_prior_basis_covers_every_draws_state_box():
    sim = envs.make("mountain-car")
    prior, settings = sim.default_prior(), SolveSettings(seed=2)
    basis = prior_basis(sim, prior, settings)
    low, high = sim.state_bounds(sim.theta_star_array())
    assert np.all(basis.low < low) and np.all(basis.high > high)  # wider than θ*'s box
