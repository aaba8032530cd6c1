import numpy as np
import pytest
import scipy.stats

from abcrl.envs import MountainCar, Pendulum
from abcrl.priors import BoxUniform, IndependentPrior, ParamDistribution, prior_from_spec


def test_mountain_car_box_orders_negative_parameters():
    prior = MountainCar().default_prior()
    low, high = prior.support()
    expected_low = [0.25, -1.8, 0.035, -0.105, 0.0005, 0.00125, 0.1]
    expected_high = [0.75, -0.6, 0.105, -0.035, 0.0015, 0.00375, 0.3]
    np.testing.assert_allclose(low, expected_low, rtol=1e-12)
    np.testing.assert_allclose(high, expected_high, rtol=1e-12)
    assert prior.names == MountainCar.param_names


@pytest.mark.parametrize("cls", [MountainCar, Pendulum])
def test_samples_fill_the_box_and_stay_inside(cls):
    prior = cls().default_prior()
    x = prior.sample(np.random.default_rng(0), 20000)
    low, high = prior.support()
    assert x.shape == (20000, prior.dim)
    assert np.all(x >= low) and np.all(x < high)
    # Uniform: every coordinate reaches both ends of its interval.
    frac = (x - low) / (high - low)
    assert np.all(frac.min(axis=0) < 0.001) and np.all(frac.max(axis=0) > 0.999)
    assert np.allclose(frac.mean(axis=0), 0.5, atol=0.01)


def test_sampling_depends_only_on_the_generator():
    prior = Pendulum().default_prior()
    a = prior.sample(np.random.default_rng(3), 5)
    b = prior.sample(np.random.default_rng(3), 5)
    c = prior.sample(np.random.default_rng(4), 5)
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_box_rejects_bad_bounds():
    with pytest.raises(ValueError, match="low < high"):
        BoxUniform(np.array([0.0, 2.0]), np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="finite"):
        BoxUniform(np.array([0.0]), np.array([np.inf]))
    with pytest.raises(ValueError, match=r"empty: θ\*\[1\] = 0"):
        BoxUniform.around(np.array([1.0, 0.0]))


def test_independent_prior_with_scipy_distributions():
    prior = IndependentPrior(
        [
            ParamDistribution("a", "uniform", {"loc": -2.0, "scale": 1.0}),
            ParamDistribution("b", "truncnorm", {"a": -1.0, "b": 2.0, "loc": 0.0, "scale": 1.0}),
            ParamDistribution("c", "loguniform", {"a": 1e-3, "b": 1e-1}),
            ParamDistribution("d", "normal", {"loc": 5.0, "scale": 0.1}),
        ]
    )
    x = prior.sample(np.random.default_rng(0), 20000)
    assert x[:, 0].min() >= -2.0 and x[:, 0].max() <= -1.0
    assert x[:, 1].min() >= -1.0 and x[:, 1].max() <= 2.0
    assert x[:, 2].min() >= 1e-3 and x[:, 2].max() <= 1e-1
    assert abs(x[:, 3].mean() - 5.0) < 0.01
    # The truncated normal really is one (Kolmogorov–Smirnov, fixed seed).
    assert scipy.stats.kstest(x[:, 1], scipy.stats.truncnorm(-1.0, 2.0).cdf).pvalue > 0.01
    low, high = prior.support()
    assert low.tolist()[:3] == [-2.0, -1.0, 1e-3] and high[3] == np.inf
    again = prior_from_spec(prior.to_spec())
    assert np.array_equal(
        again.sample(np.random.default_rng(5), 3), prior.sample(np.random.default_rng(5), 3)
    )


def test_independent_prior_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"parameter 'x': unknown distribution 'gauss'.*allowed"):
        IndependentPrior([ParamDistribution("x", "gauss", {})])
    with pytest.raises(ValueError, match=r"parameter 'x': uniform takes loc, scale, not mean$"):
        IndependentPrior([ParamDistribution("x", "uniform", {"mean": 1.0})])
    with pytest.raises(ValueError, match=r"truncnorm takes a, b, loc, scale, not lower"):
        IndependentPrior([ParamDistribution("x", "truncnorm", {"lower": 1.0})])
    with pytest.raises(ValueError, match=r"parameter 'x': bad arguments for truncnorm"):
        IndependentPrior([ParamDistribution("x", "truncnorm", {"a": 0.0})])  # b missing
    with pytest.raises(ValueError, match=r"parameter 'x': argument scale=nan"):
        IndependentPrior([ParamDistribution("x", "norm", {"scale": float("nan")})])
    with pytest.raises(ValueError, match="duplicate"):
        IndependentPrior([ParamDistribution("x", "norm"), ParamDistribution("x", "norm")])
    with pytest.raises(ValueError, match="unknown prior kind"):
        prior_from_spec({"kind": "pickle"})


def test_box_spec_round_trip():
    prior = MountainCar().default_prior()
    again = prior_from_spec(prior.to_spec())
    assert np.array_equal(again.low, prior.low) and again.names == prior.names
