"""Error metrics: the paper's per-state L2-in-time error on a window, RMSE, and seed statistics.

A seed whose truth or estimate holds NaN or inf is *diverged*: it is counted and listed, never
averaged in. ``window_weights`` / ``window_errors`` compute the same L2 errors for many windows
at once as one jitted weighted sum over time (the streamed Monte Carlo path).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError


def _window_mask(t: np.ndarray, window: tuple[float, float] | None) -> np.ndarray:
    if window is None:
        return np.ones_like(t, dtype=bool)
    t0, t1 = map(float, window)
    if not t0 < t1:
        raise JaxobsError(f"window: expected (t0, t1) with t0 < t1, got {window!r}")
    tol = 1e-9 * max(1.0, abs(t1))
    mask = (t >= t0 - tol) & (t <= t1 + tol)
    if mask.sum() < 2:
        raise JaxobsError(f"window: {window!r} holds fewer than 2 samples of t")
    return mask


def _check(t, x, x_hat):
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    x_hat = np.asarray(x_hat, dtype=float)
    if x.shape != x_hat.shape:
        raise JaxobsError(f"x_hat: expected shape {x.shape} (as x), got {x_hat.shape}")
    if x.ndim < 2 or x.shape[-2] != t.shape[0]:
        raise JaxobsError(f"x: expected shape (..., {t.shape[0]}, n) to match t, got {x.shape}")
    return t, x, x_hat


def l2_error(t, x, x_hat, window: tuple[float, float] | None = None) -> np.ndarray:
    """Per-state L2 norm in time of x - x_hat on ``window`` by the trapezoid rule.

    t (N+1,), x and x_hat (..., N+1, n) -> (..., n): sqrt(int_{t0}^{t1} e_i(t)^2 dt).
    """
    t, x, x_hat = _check(t, x, x_hat)
    m = _window_mask(t, window)
    e2 = (x - x_hat)[..., m, :] ** 2
    return np.sqrt(np.trapezoid(e2, t[m], axis=-2))


def rmse(t, x, x_hat, window: tuple[float, float] | None = None) -> np.ndarray:
    """Per-state root mean square error over the samples in ``window``: (..., n)."""
    t, x, x_hat = _check(t, x, x_hat)
    m = _window_mask(t, window)
    return np.sqrt(np.mean((x - x_hat)[..., m, :] ** 2, axis=-2))


def diverged_seeds(*arrays) -> np.ndarray:
    """(S,) bool: True where any of the (S, ...) arrays has a non-finite entry for that seed."""
    flags = None
    for a in arrays:
        a = np.asarray(a)
        bad = ~np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
        flags = bad if flags is None else flags | bad
    return flags


class SeedStatistics(NamedTuple):
    """Statistics over the finite seeds: mean, std, median (n,), plus who diverged."""

    mean: np.ndarray
    std: np.ndarray
    median: np.ndarray
    n_seeds: int
    n_diverged: int
    diverged: np.ndarray  # indices of diverged seeds

    def to_json(self) -> dict:
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "median": self.median.tolist(),
            "n_seeds": self.n_seeds,
            "diverged": self.n_diverged,
            "diverged_seeds": self.diverged.tolist(),
        }


def seed_statistics(errors, diverged: np.ndarray | None = None) -> SeedStatistics:
    """Aggregate per-seed errors (S, n); seeds flagged in ``diverged`` or non-finite are left out.

    With every seed diverged the statistics are NaN (and n_diverged == S says why).
    """
    errors = np.asarray(errors, dtype=float)
    if errors.ndim != 2:
        raise JaxobsError(f"errors: expected shape (S, n), got {errors.shape}")
    bad = ~np.all(np.isfinite(errors), axis=1)
    if diverged is not None:
        bad = bad | np.asarray(diverged, dtype=bool)
    good = errors[~bad]
    n = errors.shape[1]
    if good.shape[0] == 0:
        nan = np.full(n, np.nan)
        return SeedStatistics(nan, nan, nan, errors.shape[0], int(bad.sum()), np.flatnonzero(bad))
    std = good.std(axis=0, ddof=1) if good.shape[0] > 1 else np.zeros(n)
    return SeedStatistics(
        good.mean(axis=0), std, np.median(good, axis=0), errors.shape[0], int(bad.sum()),
        np.flatnonzero(bad),
    )


def window_label(window: tuple[float, float]) -> str:
    """"0-15" for (0.0, 15.0)."""
    return "-".join(f"{v:g}" for v in window)


def error_summary(t, x, x_hat, windows=((0.0, 15.0), (5.0, 15.0))) -> dict:
    """Per-window L2 statistics over seeds, with divergence counted once for all windows.

    x, x_hat (S, N+1, n) -> {"windows": {"0-15": SeedStatistics.to_json(), ...},
    "diverged": count, "diverged_seeds": [...], "per_seed": {"0-15": (S, n) list}}.
    """
    t, x, x_hat = _check(t, x, x_hat)
    with np.errstate(invalid="ignore", over="ignore"):
        errs = np.stack([l2_error(t, x, x_hat, w) for w in windows], axis=1)
    return summary_of_errors(errs, diverged_seeds(x, x_hat), windows)


def summary_of_errors(errors, diverged, windows) -> dict:
    """``error_summary``'s dict from per-seed L2 errors (S, W, n) over the W ``windows`` and the
    diverged flags (S,) (bool): the statistics leave the diverged seeds out."""
    errors, bad = np.asarray(errors), np.asarray(diverged, dtype=bool)
    out: dict = {"windows": {}, "per_seed": {}}
    for i, w in enumerate(windows):
        e = np.ascontiguousarray(errors[:, i])
        out["windows"][window_label(w)] = seed_statistics(e, bad).to_json()
        out["per_seed"][window_label(w)] = e
    out["diverged"] = int(bad.sum())
    out["diverged_seeds"] = np.flatnonzero(bad).tolist()
    return out


def window_weights(t, windows) -> np.ndarray:
    """Trapezoid weights (W, N+1) of each window on the grid t: e2 @ weights[w] equals
    ``np.trapezoid(e2[mask_w], t[mask_w])`` up to the order of the additions."""
    t = np.asarray(t, dtype=float)
    out = np.zeros((len(windows), t.shape[0]))
    for i, w in enumerate(windows):
        idx = np.flatnonzero(_window_mask(t, w))
        dt = np.diff(t[idx])
        out[i, idx[:-1]] += 0.5 * dt
        out[i, idx[1:]] += 0.5 * dt
    return out


def _window_errors(weights, x, x_hat, covering):
    e2 = (x - x_hat) ** 2  # (S, M, n)
    l2 = jnp.sqrt(jnp.stack([jnp.einsum("smn,m->sn", e2, w, precision="highest")
                             for w in weights], axis=1))
    if covering is None:  # non-finite iff some x or x_hat entry is (or e2 overflows)
        return l2, ~jnp.isfinite(jnp.sum(e2, axis=(1, 2)))
    return l2, ~jnp.all(jnp.isfinite(l2[:, covering]), axis=-1)


window_errors_jit = jax.jit(_window_errors, static_argnums=3)


def window_errors(weights, x, x_hat):
    """Per-seed L2 errors (S, W, n) of x - x_hat (S, M, n) under ``window_weights`` (W, M), and
    the (S,) diverged flags (a non-finite entry in x or x_hat, or squared errors that overflow),
    jitted: device arrays stay on their device and only the small results leave it. A window
    that weighs every sample (such as (0, T)) gives the flags; otherwise one more pass does."""
    w = np.asarray(weights)
    covering = next((i for i in range(w.shape[0]) if np.all(w[i] > 0)), None)
    return window_errors_jit(w, x, x_hat, covering)
