import numpy as np
import pytest

from jaxobs import JaxobsError
from jaxobs.metrics import error_summary, l2_error, rmse, seed_statistics


def test_l2_error_is_trapezoid_on_window():
    t = np.linspace(0.0, 15.0, 15001)
    x = np.zeros((2, t.size, 2))
    x_hat = np.stack([np.stack([np.sin(t), np.ones_like(t)], -1)] * 2)
    e = l2_error(t, x, x_hat, (5.0, 15.0))
    exact_sin = np.sqrt(5.0 - (np.sin(30.0) - np.sin(10.0)) / 4.0)
    np.testing.assert_allclose(e[:, 0], exact_sin, rtol=1e-6)
    np.testing.assert_allclose(e[:, 1], np.sqrt(10.0), rtol=1e-12)
    np.testing.assert_allclose(rmse(t, x, x_hat)[:, 1], 1.0)


def test_diverged_seeds_are_counted_not_averaged():
    t = np.linspace(0, 1, 11)
    x = np.zeros((3, 11, 1))
    x_hat = np.ones((3, 11, 1))
    x_hat[1, 5, 0] = np.nan
    x_hat[2, 7, 0] = 3.0
    out = error_summary(t, x, x_hat, windows=((0.0, 1.0),))
    assert out["diverged"] == 1 and out["diverged_seeds"] == [1]
    w = out["windows"]["0-1"]
    # seed 0: e = 1 on [0, 1] -> 1; seed 2: e^2 = 9 at one sample -> sqrt(1 + 8 * 0.1)
    assert w["mean"] == pytest.approx([(1.0 + np.sqrt(1.8)) / 2])
    assert w["median"] == pytest.approx([(1.0 + np.sqrt(1.8)) / 2])
    s = seed_statistics(np.full((2, 3), np.inf))
    assert s.n_diverged == 2 and np.all(np.isnan(s.mean))


def test_metric_errors():
    t = np.linspace(0, 1, 11)
    with pytest.raises(JaxobsError, match="x_hat"):
        l2_error(t, np.zeros((11, 2)), np.zeros((11, 3)))
    with pytest.raises(JaxobsError, match="window"):
        l2_error(t, np.zeros((11, 2)), np.zeros((11, 2)), (2.0, 3.0))


def test_window_errors_match_l2_error_and_flag_non_finite_seeds():
    from jaxobs.metrics import window_errors, window_weights

    t = np.linspace(0.0, 2.0, 201)
    rng = np.random.default_rng(0)
    x, x_hat = rng.normal(size=(3, 201, 2)), rng.normal(size=(3, 201, 2))
    x_hat[2, 7, 1] = np.inf
    windows = ((0.0, 2.0), (0.5, 1.5))
    l2, bad = window_errors(window_weights(t, windows), x, x_hat)
    assert np.asarray(bad).tolist() == [False, False, True]
    for i, w in enumerate(windows):
        np.testing.assert_allclose(np.asarray(l2)[:2, i], l2_error(t, x[:2], x_hat[:2], w),
                                   rtol=1e-13, atol=0)
    x_hat[1, 3, 0] = np.nan  # outside the second window: flagged without a covering window
    _, bad = window_errors(window_weights(t, windows[1:]), x, x_hat)
    assert np.asarray(bad).tolist() == [False, True, True]
    with pytest.raises(JaxobsError, match="window"):
        window_weights(t, ((3.0, 4.0),))
