"""NEES / NIS and their chi-square bands on synthetic Gaussian errors."""

import numpy as np
import pytest
from scipy.stats import chi2

from jaxobs._validation import JaxobsError
from jaxobs.consistency import chi2_band, consistency_summary, nees, nis

SEEDS, STEPS, N = 100, 200, 3


def gaussian_errors(seed=0):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((STEPS, N, N))
    P = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(N)  # a different covariance per step
    L = np.linalg.cholesky(P)
    e = np.einsum("kij,skj->ski", L, rng.standard_normal((SEEDS, STEPS, N)))
    truth = rng.standard_normal((SEEDS, STEPS, N))
    return truth + e, truth, np.broadcast_to(P, (SEEDS, STEPS, N, N))


def test_right_covariance_is_inside_the_band():
    est, truth, P = gaussian_errors()
    values = nees(est, truth, P)
    assert values.shape == (SEEDS, STEPS)
    s = consistency_summary(values, N)
    assert s["seeds"] == SEEDS and s["steps"] == STEPS and s["dof"] == N
    assert abs(s["mean"] - N) < 0.1
    assert 0.9 <= s["fraction_inside"] <= 0.99  # 95% band: about 0.95 of the steps
    assert s["time_average_inside"]


def test_covariance_two_times_too_small_is_outside():
    est, truth, P = gaussian_errors(1)
    s = consistency_summary(nis(est - truth, P / 2), N)  # NIS is the same statistic
    assert abs(s["mean"] - 2 * N) < 0.2
    assert s["fraction_inside"] < 0.01 and s["fraction_above"] > 0.99
    assert not s["time_average_inside"]


def test_band_is_the_chi_square_quantile_of_the_seed_average():
    lo, hi = chi2_band(3, 50, 0.95)
    assert lo == pytest.approx(chi2.ppf(0.025, 150) / 50)
    assert hi == pytest.approx(chi2.ppf(0.975, 150) / 50)
    assert lo < 3 < hi
    with pytest.raises(JaxobsError, match="confidence: expected a number in"):
        chi2_band(3, 50, 95)
    with pytest.raises(JaxobsError, match=r"covariances: expected shape \(\.\.\., 3, 3\)"):
        nees(np.zeros((2, 3)), np.zeros((2, 3)), np.eye(2))
