"""RMSE, NEES and GOSPA against cases worked by hand and a consistent Gaussian."""
from __future__ import annotations

import numpy as np
import pytest

from tracking.metrics import gospa, nees, nees_band, nees_in_band, rmse


def test_rmse_by_hand():
    assert rmse(np.array([[3.0, 4.0], [0.0, 0.0]]), np.zeros((2, 2))) == pytest.approx(np.sqrt(12.5))
    with pytest.raises(ValueError, match="equal shapes"):
        rmse(np.zeros((2, 3)), np.zeros((3, 3)))


def test_nees_of_a_consistent_gaussian_sits_in_its_band():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    C = A @ A.T + np.eye(6)
    e = rng.multivariate_normal(np.zeros(6), C, size=(4000, 4))
    v = nees(e, np.broadcast_to(C, (4000, 4, 6, 6)))
    assert abs(nees_in_band(v, 6) - 0.95) < 0.02
    assert nees_in_band(v, 6, axis=1) > 0.9                     # means over 4 runs
    assert nees_in_band(4 * v, 6) < 0.6                          # an overconfident filter fails
    lo, hi = nees_band(6, 100)
    assert lo < 6 < hi and hi - lo < 2


def test_gospa_parts_by_hand():
    truth = np.array([[0.0, 0, 0], [100, 0, 0], [200, 0, 0]])
    est = np.array([[3.0, 4, 0], [100, 0, 1], [500, 500, 0]])     # 5 m, 1 m, one false, one missed
    g = gospa(est, truth, c=10.0, p=2.0)
    assert g.localisation == pytest.approx(26.0)
    assert (g.n_missed, g.n_false) == (1, 1)
    assert g.missed == g.false == pytest.approx(50.0)
    assert g.distance == pytest.approx(np.sqrt(126.0))
    empty = gospa(np.zeros((0, 3)), truth)
    assert empty.n_missed == 3 and empty.false == 0


def test_gospa_rejects_bad_parameters():
    with pytest.raises(ValueError, match="c > 0"):
        gospa(np.zeros((1, 3)), np.zeros((1, 3)), c=0.0)
