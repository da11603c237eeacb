"""Counter-based normal draws: Philox2x32-10 bits and the Box-Muller transform, keyed by
(seed, step, draw).

Draws 2j and 2j+1 of time step k for seed s are a pure function of (s, k, j): Philox2x32-10
(Salmon et al., "Parallel random numbers: as easy as 1, 2, 3", SC 2011; the Random123 family of
cuRAND and ``numpy.random.Philox``) with key s mod 2^32 and counter (k, j + 2^12 stream +
2^16 (s div 2^32)) gives two 32-bit words (w0, w1), and

    r = sqrt(-2 log u),  u = (w0 + 1/2) 2^-32 in (0, 1),  phi uniform from w1 (``unit_circle``),
    draw 2j + i*(draw 2j+1) = r e^{i phi}   (one complex128 per pair).

So the same seed gives the same draws in any batch, chunk, order or device count, with no key
splitting and nothing carried between steps (seeds below 2^48, pairs per step below 2^12,
16 streams). Each normal carries 32 bits of radius and 32 of angle: |z| < 6.77 (the mass beyond
is 1.3e-11 per draw) and values are exact to about 1e-9 relative, far below any Monte Carlo error.
log, sin and cos are evaluated here as elementwise polynomials (no libm call, no division), which
XLA vectorizes on every backend. One complex result per pair keeps XLA:CPU from recomputing the
pair's bits once per consumer (a stack of the q rows costs ~15x more: each row recomputes them).
``tests/test_random.py`` checks Random123's known-answer vectors, normality (Kolmogorov-Smirnov,
moments) and independence across steps, seeds and components.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError, device_array

GENERATORS = ("philox", "threefry")  # philox: this module; threefry: jax.random (the old path)

_M = np.uint64(0xD256D193)  # Philox2x32 multiplier
_M32 = np.uint32(0xD256D193)  # the same, for the low word (a uint32 product: mod 2^32)
_W = np.uint32(0x9E3779B9)  # key increment (golden ratio)


def philox2x32(key, counter, rounds: int = 10):
    """Philox2x32 of ``counter`` (2 uint32 arrays) under ``key`` (a uint32 array): 2 uint32
    arrays, elementwise (broadcasting); ``rounds=10`` is the standard Philox2x32-10.

    The 64-bit product's high word comes from a uint64 multiply, its low word from a uint32
    one (the same bits): taking both from the uint64 product kept XLA:CPU's loop from
    vectorizing, 9.5 against 4.7 ns per entry here (process CPU time, 32,000 entries,
    interleaved, load average 6.4)."""
    k = jnp.asarray(key, jnp.uint32)
    c0, c1 = (jnp.asarray(c, jnp.uint32) for c in counter)
    for r in range(rounds):
        high = ((c0.astype(jnp.uint64) * _M) >> 32).astype(jnp.uint32)
        c0, c1 = high ^ k ^ c1, c0 * _M32
        if r < rounds - 1:
            k = k + _W
    return c0, c1


def seed_key(seeds):
    """Philox key words of integer seeds (S,): (s mod 2^32, s div 2^32), each (S,) uint32."""
    s = np.asarray(seeds).astype(np.int64)
    if s.size and (s.min() < 0 or s.max() >= 2**48):
        raise JaxobsError(f"seeds: expected integers in [0, 2^48), got {s.min()}..{s.max()}")
    s = s.astype(np.uint64)
    return (device_array(s & np.uint64(0xFFFFFFFF), np.uint32),
            device_array(s >> np.uint64(32), np.uint32))


def _horner(z, coeffs):
    acc = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        acc = c + z * acc
    return acc


# Taylor coefficients of sin(r)/r and cos(r) in r^2: on |r| <= pi/4 the first omitted terms are
# below 2e-17, so the polynomials are exact to rounding (the reduction below is exact).
_SIN = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(9))
_COS = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(10))
_LOG = tuple(2.0 / (2 * k + 1) for k in range(11))  # log m = sum 2 s^(2k+1) / (2k+1)
_LN2 = math.log(2.0)
_SQRT2 = math.sqrt(2.0)
# linear approximation of 1/d on [1 + sqrt(1/2), 1 + sqrt(2)] (the chord through the ends, moved
# halfway to the tangent): relative error below 3%
_D0, _D1 = 1.0 + math.sqrt(0.5), 1.0 + math.sqrt(2.0)
_INV_B = 1.0 / (_D0 * _D1)
_INV_A = (1.0 / _D0 + _INV_B * _D0 + 2.0 / math.sqrt(_D0 * _D1)) / 2.0


def unit_circle(w):
    """(cos phi, sin phi) of a uniform angle phi given by a uint32 word: the top two bits pick
    the quadrant, the other 30 an exactly reduced offset r in (-pi/4, pi/4) (phi = quadrant pi/2
    + r; uniform on the circle), sin r and cos r by their Taylor polynomials. Elementwise
    arithmetic only (no libm call, no range check), float64."""
    quad = (w >> 30).astype(jnp.float64)
    frac = ((w & np.uint32(0x3FFFFFFF)).astype(jnp.float64) + 0.5) * 2.0**-30  # (0, 1)
    r = (frac - 0.5) * (0.5 * np.pi)
    z = r * r
    s = r * _horner(z, _SIN)
    c = _horner(z, _COS)
    odd = (quad == 1.0) | (quad == 3.0)
    cos_phi = jnp.where(odd, s, c)
    sin_phi = jnp.where(odd, c, s)
    cos_phi = jnp.where((quad == 1.0) | (quad == 2.0), -cos_phi, cos_phi)
    sin_phi = jnp.where(quad >= 2.0, -sin_phi, sin_phi)
    return cos_phi, sin_phi


def log_unit(w):
    """log u of u = (w + 1/2) 2^-32 in (0, 1) for a uint32 word w, float64, by elementwise
    arithmetic: u = 2^e m with m in [sqrt(1/2), sqrt(2)) read from the bits of u, and
    log m = 2 atanh(s), s = (m - 1) / (m + 1), |s| < 0.172, by its series (exact to rounding)."""
    u = (w.astype(jnp.float64) + 0.5) * 2.0**-32
    bits = jax.lax.bitcast_convert_type(u, jnp.uint64)
    mant = jax.lax.bitcast_convert_type(
        (bits & np.uint64(0x000FFFFFFFFFFFFF)) | np.uint64(0x3FF0000000000000), jnp.float64)
    # the biased exponent (< 2^11) as a float64, without an int64 -> float64 conversion
    expo = jax.lax.bitcast_convert_type((bits >> 52) | np.uint64(0x4330000000000000),
                                        jnp.float64) - (2.0**52 + 1023.0)
    big = mant >= _SQRT2
    mant = jnp.where(big, 0.5 * mant, mant)
    expo = jnp.where(big, expo + 1.0, expo)
    # 1 / (mant + 1) without a division (XLA:CPU would not fuse a divide that has two users and
    # recomputes the bits feeding it): a linear start good to 3%, then 4 Newton steps (~1e-24)
    d = mant + 1.0
    inv = _INV_A - _INV_B * d
    for _ in range(4):
        inv = inv * (2.0 - d * inv)
    s = (mant - 1.0) * inv
    return expo * _LN2 + s * _horner(s * s, _LOG)


def box_muller(w0, w1):
    """A standard normal pair from two uint32 words, as one complex128 r e^{i phi}."""
    r = jnp.sqrt(-2.0 * log_unit(w0))
    c, s = unit_circle(w1)
    return jax.lax.complex(r * c, r * s)


def normal_pairs(key, step, n_pairs: int, stream: int = 0) -> list:
    """Pairs 0..n_pairs-1 of time step ``step`` (a scalar, or an array like the key words) for
    the seeds of ``key`` (``seed_key``): a list of complex128 arrays, real part draw 2j,
    imaginary part draw 2j+1. ``stream`` (< 16) separates independent uses of one seed."""
    lo, hi = key
    step = jnp.broadcast_to(jnp.asarray(step).astype(jnp.uint32), lo.shape)
    high = (hi << 16) | np.uint32(stream << 12)
    return [box_muller(*philox2x32(lo, (step, high | np.uint32(j)))) for j in range(n_pairs)]


def normals(key, step, q: int, stream: int = 0):
    """Draws 0..q-1 of time step ``step`` (``normal_pairs``), stacked: (q, S) float64."""
    rows = []
    for z in normal_pairs(key, step, -(-q // 2), stream):
        rows += [jnp.real(z), jnp.imag(z)]
    return jnp.stack(rows[:q])


def normal_block(seeds, steps: int, q: int, stream: int = 0):
    """Draws for steps 0..steps-1 of each seed, seeds-first (S, steps, q) float64 (tests, small
    sizes; the simulation draws a block of steps at a time inside its scan)."""
    return _normal_block(seed_key(seeds), steps, q, stream)


@partial(jax.jit, static_argnums=(1, 2, 3))
def _normal_block(key, steps: int, q: int, stream: int):
    z = jax.vmap(lambda k: normals(key, k, q, stream))(jnp.arange(steps))  # (steps, q, S)
    return jnp.transpose(z, (2, 0, 1))
