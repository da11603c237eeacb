"""Counter-based normal draws: Random123's known answers, normality, independence, and the same
draws for a seed whatever the batch."""

import numpy as np
import pytest
from scipy import stats

from jaxobs import JaxobsError
from jaxobs.random import log_unit, normal_block, philox2x32, seed_key, unit_circle


@pytest.mark.parametrize("key, counter, expected", [
    (0x00000000, (0x00000000, 0x00000000), (0xFF1DAE59, 0x6CD10DF2)),
    (0xFFFFFFFF, (0xFFFFFFFF, 0xFFFFFFFF), (0x2C3F628B, 0xAB4FD7AD)),
    (0x13198A2E, (0x243F6A88, 0x85A308D3), (0xDD7CE038, 0xF62A4C12)),
])
def test_philox2x32_known_answers(key, counter, expected):
    # Random123's kat_vectors for philox2x32_10
    out = philox2x32(np.uint32(key), tuple(np.uint32(c) for c in counter))
    assert tuple(int(v) for v in out) == expected


def test_log_and_circle_match_libm():
    w = np.random.default_rng(0).integers(0, 2**32, 20000, dtype=np.uint64).astype(np.uint32)
    w = np.concatenate([w, np.array([0, 1, 2**31, 2**32 - 1], dtype=np.uint32)])
    u = (w.astype(float) + 0.5) * 2.0**-32
    np.testing.assert_allclose(np.asarray(log_unit(w)), np.log(u), rtol=1e-15, atol=0)
    quad = w >> 30
    phi = (quad + ((w & 0x3FFFFFFF) + 0.5) * 2.0**-30 - 0.5) * (np.pi / 2)
    c, s = (np.asarray(a) for a in unit_circle(w))
    np.testing.assert_allclose(c, np.cos(phi), rtol=0, atol=1e-15)  # phi itself: 1 ulp of 2 pi
    np.testing.assert_allclose(s, np.sin(phi), rtol=0, atol=1e-15)


def test_draws_are_standard_normal():
    z = np.asarray(normal_block(np.arange(200), 60, 6))  # (200, 60, 6): 72,000 draws
    flat = z.ravel()
    assert stats.kstest(flat, "norm").pvalue > 1e-3
    for comp in range(6):  # each component alone
        assert stats.kstest(z[..., comp].ravel(), "norm").pvalue > 1e-3
    se = 1 / np.sqrt(flat.size)
    assert abs(flat.mean()) < 4 * se
    assert abs(flat.var() - 1) < 4 * np.sqrt(2) * se
    assert abs(stats.skew(flat)) < 4 * np.sqrt(6) * se
    assert abs(stats.kurtosis(flat)) < 4 * np.sqrt(24) * se
    assert np.abs(flat).max() < 6.8  # 32 bits of radius


def test_draws_are_uncorrelated_across_steps_seeds_and_components():
    z = np.asarray(normal_block(np.arange(300), 80, 6))
    lim = 4 / np.sqrt(z.shape[0] * z.shape[1])
    c = np.corrcoef(z.reshape(-1, 6).T)  # components, including the two of a Box-Muller pair
    assert np.abs(c - np.eye(6)).max() < lim
    for lag in (1, 2, 7):  # steps
        a, b = z[:, :-lag].ravel(), z[:, lag:].ravel()
        assert abs(np.corrcoef(a, b)[0, 1]) < 4 / np.sqrt(a.size)
    a, b = z[:-1].ravel(), z[1:].ravel()  # neighbouring seeds
    assert abs(np.corrcoef(a, b)[0, 1]) < 4 / np.sqrt(a.size)
    # squares too (a dependence that leaves the correlation of the values at zero)
    assert abs(np.corrcoef(a**2, b**2)[0, 1]) < 4 / np.sqrt(a.size)
    r2 = z[..., 0] ** 2 + z[..., 1] ** 2  # a pair's radius is chi-square(2): exponential(2)
    assert stats.kstest(r2.ravel(), "expon", args=(0, 2)).pvalue > 1e-3


def test_same_seed_same_draws_whatever_the_batch():
    a = np.asarray(normal_block([5, 6, 7, 2**40 + 3], 10, 6))
    b = np.asarray(normal_block([7], 10, 6))
    c = np.asarray(normal_block(np.arange(8), 10, 6))
    np.testing.assert_array_equal(a[2], b[0])
    np.testing.assert_array_equal(a[:3], c[5:8])
    assert not np.array_equal(a[3], c[3])  # the high word of the seed counts
    with pytest.raises(JaxobsError, match="seeds"):
        seed_key([-1])
