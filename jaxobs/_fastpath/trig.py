"""sin and cos of float64 arrays as elementwise arithmetic that XLA on CPU vectorizes.

XLA:CPU evaluates a float64 ``sin`` or ``cos`` by a scalar libm call per element: about 9.5 ns
per element measured here (AMD EPYC, AVX2, one thread), 15 ns for a sin and a cos of one
argument, against about 5 ns for both computed as plain arithmetic that the compiler vectorizes
(``cis``: one pass for both). In the fast Monte Carlo path of the arm's filters, libm's sin and
cos were about a third of a step.

The scheme is fdlibm's: reduce x = k pi/2 + r with |r| <= pi/4 by a three-part Cody-Waite
constant (exact products for |k| < 2^20), evaluate fdlibm's ``__kernel_sin`` and
``__kernel_cos`` polynomials on r and pick by the quadrant k mod 4. Measured against numpy's
libm: at most 1 ulp apart for |x| <= 1e3, 2 ulp near 1e5 (``tests/_fastpath/test_trig.py``);
sin(-0.0) is +0.0 here. Arguments of magnitude ``LIMIT`` or more, NaN and infinities are not
reduced accurately by this scheme: when any element of the array has one, the whole array goes
to ``lax.sin`` / ``lax.cos`` instead (one ``lax.cond`` per call), so a diverged seed costs
speed, never accuracy (the check, ``in_range``, cost about 8% of the NLPV observer's fast step
as one boolean reduction over all rows: 146 against 134 ns per seed-step without it,
in-process interleaved A/B, load 5-6; with the rows combined first its kernels' share of the
step's samples under ``perf`` fell from 6.2% to about 3.5%; one check per step instead of
one per level gained 1-2%, inside the noise: ``fusion`` fact 8).
The quadrant k mod 4 is read from the low bits of k + 1.5 * 2^52 and the signs flipped by an
XOR of the sign bit (before: floor, four comparisons and two selections in floats): the same
numbers bit for bit (400,000 arguments up to 1e5 in magnitude), the NLPV observer's fast step
-2.8% / -4.6% by the median of 21 / 31 interleaved in-process pairs (1000 seeds x 2001 steps,
process CPU, load 0.5-0.6), the EKF's -1%.
``fusion.staged`` computes every float64 sin and cos this way
(``sincos_parts``: the rows of a level in parts by what is read of them).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

LIMIT = 1.0e5  # below 2^20 pi/2, where the three-part reduction stays exact
_ROUNDING = 6755399441055744.0  # 1.5 * 2^52: k + _ROUNDING holds the integer k in its low bits

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21)
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)


def _horner(z, coeffs):
    acc = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        acc = c + z * acc
    return acc


def _kernels(x):
    """(sin x, cos x) by reduction and the fdlibm kernels, valid for |x| < LIMIT."""
    k = jnp.round(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
    z = r * r
    s = r + (z * r) * _horner(z, _S)
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz) + (z * z) * _horner(z, _C))
    # the quadrant k mod 4 from the low bits of k + 1.5 * 2^52 (exact for |k| < 2^51; AVX2 has
    # no f64 -> i64 conversion, a bitcast is free); the sign flips as an XOR of the sign bit
    q = jax.lax.bitcast_convert_type(k + _ROUNDING, jnp.int64)
    odd = (q & 1) == 1
    sin_x = _flip(jnp.where(odd, c, s), (q & 2) << 62)
    cos_x = _flip(jnp.where(odd, s, c), ((q + 1) & 2) << 62)
    return sin_x, cos_x


def _flip(v, sign_bit):
    """v (float64) with its sign bit XORed with ``sign_bit`` (int64: 0 or 1 << 63)."""
    return jax.lax.bitcast_convert_type(
        jax.lax.bitcast_convert_type(v, jnp.int64) ^ sign_bit, jnp.float64)


def cis(x, finish=None):
    """cos x + i sin x (complex128) of a float64 array: both from one pass over x.

    One complex output keeps XLA from computing the reduction and both polynomials once per
    output (a sin and a cos returned as two arrays cost twice as much: two loops).
    ``finish``, if given, is applied to the result inside each branch of the range check, so
    that it fuses with the computation (``fusion`` uses it to keep the loop on one thread).
    """
    done = finish if finish is not None else (lambda z: z)
    return sincos_parts(jnp.asarray(x)[None], (("cis", 1),), lambda z: done(z[0]))[0]


def in_range(x):
    """True when every element of the float64 array x (k, ...) is below ``LIMIT`` in magnitude
    (False for a NaN or an infinity): where the polynomials of ``sincos_parts`` apply.

    The rows' comparisons are combined elementwise first (one fused loop over the k rows) and
    only the (...,) result is reduced: XLA:CPU reduces a boolean array one byte at a time (and
    a max over the leading axis row by row), so reducing k times fewer booleans is most of the
    check's cost saved. One check of (k, 1000) in a 20000-step scan, by process CPU on this
    machine: k = 3 0.72 against 1.42 us, k = 8 1.3 against 3.7, k = 26 8.3 against 26.5."""
    a = jnp.abs(jnp.asarray(x))
    if a.ndim < 2:
        return jnp.all(a < LIMIT)
    return jnp.all(functools.reduce(jnp.logical_and, [a[i] < LIMIT for i in range(a.shape[0])]))


def sincos_parts(x, parts, finish=None):
    """Of the rows of a float64 array x (k, ...), taken in ``parts`` [(kind, number of rows)]
    in order: cis of a "cis" part (complex128), sin of a "sin" part and cos of a "cos" part
    (float64), one array per part, all under one range check of x (module docstring).

    A row whose sine alone is read costs its reduction and both polynomials but not the cosine's
    selection, and is stored and read back as one float64 instead of a complex128: the NLPV
    observer's sin(q1), sin(q2) (12 of its 19 rows per step) as a "sin" part took 4-11% less
    CPU per seed-step than all rows as one cis (interleaved A/B, load 5-6, identical numbers).
    ``finish``, if given, is applied to each result inside each branch (``cis``).
    """
    x = jnp.asarray(x)
    if x.dtype != jnp.float64:
        raise TypeError(f"x: expected a float64 array, got {x.dtype}")
    done = finish if finish is not None else (lambda z: z)

    def each(v, sin_cos):
        out, start = [], 0
        for kind, rows in parts:
            s, c = sin_cos(v[start:start + rows])
            start += rows
            out.append(done(jax.lax.complex(c, s) if kind == "cis" else s if kind == "sin"
                            else c))
        return tuple(out)

    return jax.lax.cond(in_range(x), lambda v: each(v, _kernels),
                        lambda v: each(v, lambda u: (jnp.sin(u), jnp.cos(u))), x)


def sincos(x):
    """(sin x, cos x) of a float64 array, elementwise (module docstring); other dtypes go to
    ``jnp.sin`` / ``jnp.cos``."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float64:
        return jnp.sin(x), jnp.cos(x)
    z = cis(x)
    return jnp.imag(z), jnp.real(z)
