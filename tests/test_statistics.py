import math

import numpy as np
import pytest

from abcrl.rollout import horizon_for, utility_range
from abcrl.statistics import UtilityStatistic, hoeffding_bound


def test_horizon_and_utility_range():
    assert horizon_for(0.99) == 459  # 0.99^458 = 0.01002 > 0.01 ≥ 0.99^459 = 0.00992
    assert 0.99**459 <= 0.01 < 0.99**458
    assert utility_range((0.0, 1.0), 0.99, 459) == pytest.approx(99.0079, abs=1e-4)
    assert utility_range((-1.0, 0.0), 0.99, 459) == pytest.approx(99.0079, abs=1e-4)


def test_hoeffding_bound_worked_numbers():
    u = utility_range((0.0, 1.0), 0.99, 459)
    # 99.0079 · sqrt(ln 4 · 200 / (2·100·100)) = 99.0079 · 0.117741 = 11.657
    assert hoeffding_bound(100, 100, 0.5, u) == pytest.approx(11.657, abs=1e-3)
    # 99.0079 · sqrt(ln 4 · 1100 / (2·1000·100)) = 99.0079 · 0.087319 = 8.6453
    assert hoeffding_bound(1000, 100, 0.5, u) == pytest.approx(8.6453, abs=1e-3)
    # δ = 0.05, N_dat = N_trj = 10, U_range = 1: sqrt(ln 40 · 20 / 200) = 0.60736
    assert hoeffding_bound(10, 10, 0.05, 1.0) == pytest.approx(0.60736, abs=1e-5)
    assert hoeffding_bound(10, 10, 0.05, 0.0) == 0.0


def test_distance_by_name():
    hoeff = UtilityStatistic("hoeffding", 0.5, 99.0079)
    plain = UtilityStatistic("utility", 0.5, 99.0079)
    sims = np.array([[7.0], [8.5], [20.0]])
    b = hoeff.bound(100, 100)
    assert plain.distance([8.0], sims, [0.0]).tolist() == [1.0, 0.5, 12.0]
    np.testing.assert_allclose(
        hoeff.distance([8.0], sims, [b]), [1.0 - 11.657, 0.5 - 11.657, 12.0 - 11.657], atol=1e-3
    )
    assert plain.bound(100, 100) == 0.0 and math.isclose(b, 11.657, abs_tol=1e-3)


def test_several_policies_are_judged_each_against_its_own_and_the_worst_counts():
    st = UtilityStatistic("utility", 0.5, 10.0)
    sims = np.array([[1.0, 5.0], [1.5, 2.0]])
    # policy 0 observed 1.0, policy 1 observed 2.0: the first row's policy 1 is off by 3
    assert st.distance([1.0, 2.0], sims, [0.0, 0.0]).tolist() == [3.0, 0.5]
    # a bound term per policy: from its own episode counts
    h = UtilityStatistic("hoeffding", 0.5, 10.0)
    assert h.bound(10, 10) > h.bound(90, 90)


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown statistic 'ks'; allowed: hoeffding, utility"):
        UtilityStatistic("ks", 0.5, 1.0)
    with pytest.raises(ValueError, match="delta"):
        hoeffding_bound(1, 1, 1.5, 1.0)
    with pytest.raises(ValueError, match="n_dat"):
        hoeffding_bound(0, 1, 0.5, 1.0)
    with pytest.raises(ValueError, match="gamma"):
        horizon_for(1.0)
