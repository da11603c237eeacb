"""Input checks shared by every layer: one error type, messages that name the argument."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: The most time steps a grid may have (the compiled loops count steps in int32).
MAX_STEPS = 2**31 - 1


class JaxobsError(ValueError):
    """Bad input or an unusable result (infeasible design, malformed file, ...).

    The CLI prints its message as one line and exits non-zero.
    """


def check_shape(name: str, value, expected: Sequence[int | None]) -> np.ndarray | object:
    """Raise `JaxobsError` unless ``value`` has ``expected`` shape (None = any size)."""
    shape = tuple(np.shape(value))
    ok = len(shape) == len(expected) and all(
        e is None or e == s for e, s in zip(expected, shape, strict=True)
    )
    if not ok:
        parts = ["*" if e is None else str(e) for e in expected]
        want = "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"
        raise JaxobsError(f"{name}: expected shape {want}, got {shape}")
    return value


def check_positive(name: str, value: float) -> float:
    """``value`` as a float; raise unless it is a positive finite real number (not a string)."""
    if isinstance(value, (str, bytes, bool)) or not np.isscalar(value) and np.ndim(value) != 0:
        raise JaxobsError(f"{name}: expected a positive finite number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise JaxobsError(f"{name}: expected a positive finite number, got {value!r}") from None
    if not np.isfinite(x) or x <= 0:
        raise JaxobsError(f"{name}: expected a positive finite number, got {value!r}")
    return x


def check_choice(name: str, value: str, choices: Sequence[str]) -> str:
    if value not in choices:
        raise JaxobsError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def check_pd(name: str, matrix, *, semidefinite: bool = False) -> np.ndarray:
    """Raise unless ``matrix`` is square, symmetric and positive (semi)definite."""
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise JaxobsError(f"{name}: expected a square matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise JaxobsError(f"{name}: contains NaN or inf")
    scale = max(1.0, float(np.max(np.abs(m))))
    if np.max(np.abs(m - m.T)) > 1e-10 * scale:
        raise JaxobsError(f"{name}: expected a symmetric matrix")
    eig_min = float(np.min(np.linalg.eigvalsh(m))) if m.size else 0.0
    if (eig_min < 0 if semidefinite else eig_min <= 0):
        kind = "positive semidefinite" if semidefinite else "positive definite"
        raise JaxobsError(f"{name}: expected a {kind} matrix, smallest eigenvalue is {eig_min:.3g}")
    return m


def steps_for(dt: float, t_final: float, *, dt_name: str = "dt", t_name: str = "t_final") -> int:
    """Number of steps N with N * dt == t_final; raise unless it is a whole number (and fits the
    int32 step counters of the compiled loops)."""
    dt = check_positive(dt_name, dt)
    t_final = check_positive(t_name, t_final)
    if t_final / dt > MAX_STEPS:
        raise JaxobsError(f"{dt_name}: {dt:g} gives {t_final / dt:.3g} steps over {t_name}="
                          f"{t_final:g}, expected at most {MAX_STEPS} steps")
    n = round(t_final / dt)
    if n < 1 or abs(n * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise JaxobsError(
            f"{t_name}: expected a whole number of {dt_name}={dt:g} steps, got {t_final:g} "
            f"({t_final / dt:.6g} steps)"
        )
    return int(n)


def device_array(value, dtype=np.float64):
    """``value`` as a JAX array of ``dtype``: a tracer or a JAX array of that dtype as it is, any
    other (host) value copied to the device. ``jnp.asarray`` of a host value compiles a small
    program per new shape (~10-30 ms each on the CPU); a command building a scenario and a
    filter made ~40 of them before its real work."""
    import jax
    import jax.numpy as jnp

    if isinstance(value, jax.Array):
        return value if value.dtype == dtype else jnp.asarray(value, dtype=dtype)
    return jax.device_put(np.array(value, dtype=dtype, copy=True))
