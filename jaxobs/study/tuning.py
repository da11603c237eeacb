"""Gradient-based tuning of the MHE weights through the estimator (the paper set them by hand).

The loss of a weight setting is the Monte Carlo mean, over training seeds, of the paper's error
measure: the per-state L2 norm in time of x - x_hat on a window (default 5..15 s; trapezoid rule
on the MHE grid), summed over the states. The tuned parameters are the diagonal log-weights

    {"arrival": (n,), "process": (n,), "measurement": (p,)}

(the prior l0 of the first windows and every solver setting stay those of the base config).

The gradient is ``jax.grad`` through ``run_mhe_batched``: every window's optimum carries the
implicit-function-theorem derivative of the MHE module (one block-tridiagonal solve with the
exact Hessian per window, whatever iterations the solver ran). The alternative, unrolling k
Gauss-Newton steps per window, differentiates a truncated estimator (not the one evaluated) and
keeps every step for the backward pass. ``benchmarks/tune_mhe_gradients.py`` measured, for 4
seeds over 15 s (301 windows), the largest error against central differences of the converged
MHE's loss (relative to the largest component) and seconds per gradient (2 shared cores, noisy):

    error, s/grad   implicit 1e-6   implicit 1e-11  unrolled 1     unrolled 3     unrolled 5
    paper weights   1.8e-6 0.34     5.1e-9 0.36     1.3e-3 0.54    8.7e-7 0.68    3.8e-9 1.1
    tuned-like      1.2e-4 0.18     1.4e-7 0.39     3.1e-2 0.67    7.8e-4 1.8     1.6e-5 2.5

so the implicit derivative is the one used: as accurate as the solver's tolerance makes it, at
about the cost of the run itself, while unrolling needs 3-5 steps per window (more where the
tuned weights make the windows harder) at 2-7x the time for a comparable error.

The outer optimiser is optax (adam on the log-weights by default) with a fixed number of steps;
training and held-out test seeds are disjoint. Held-out errors are computed with
``jaxobs.metrics.l2_error`` on the MHE grid, diverged seeds counted, never averaged in.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array

from jaxobs._validation import JaxobsError
from jaxobs.estimators.mhe import (  # _ByIdentity: a static jit argument hashed by identity
    MHEConfig,
    _ByIdentity,
    check_config,
    convergence_statistics,
    mhe_jit,
    mhe_sample_indices,
    run_mhe_batched,
)
from jaxobs.metrics import diverged_seeds, l2_error
from jaxobs.simulate import Scenario, simulate

KEYS = ("arrival", "process", "measurement")
DEFAULT_WINDOW = (5.0, 15.0)


# ---------------------------------------------------------------------------------------------
# weights


def log_weights_of(config: MHEConfig, n_states: int, n_outputs: int) -> dict[str, np.ndarray]:
    """The diagonal log-weights of ``config``, broadcast to full vectors: arrival (n,),
    process (n,), measurement (p,). Raises for a non-diagonal weight matrix."""
    out = {}
    for key, size in zip(KEYS, (n_states, n_states, n_outputs), strict=True):
        w = np.asarray(getattr(config, f"{key}_weight"), dtype=float)
        if w.ndim == 2:
            if np.any(w != np.diag(np.diagonal(w))):
                raise JaxobsError(f"{key}_weight: expected a diagonal weight to tune, got {w}")
            w = np.diagonal(w)
        out[key] = np.log(np.broadcast_to(w, (size,)).astype(float))
    return out


def with_log_weights(config: MHEConfig, log_w: dict) -> MHEConfig:
    """``config`` with diagonal weights exp(log_w[key]) for the keys in ``KEYS`` (traceable)."""
    return eqx.tree_at(
        lambda c: (c.arrival_weight, c.process_weight, c.measurement_weight),
        config,
        tuple(jnp.exp(jnp.asarray(log_w[k], dtype=jnp.float64)) for k in KEYS),
    )


def weights_json(log_w: dict) -> dict[str, list[float]]:
    """{key: diagonal weight list} (exp of the log-weights)."""
    return {k: np.exp(np.asarray(log_w[k], dtype=float)).tolist() for k in KEYS}


# ---------------------------------------------------------------------------------------------
# data and loss


class MHEData(NamedTuple):
    """A seed batch on the MHE grid: y (S, M+1, p), x (S, M+1, n) the truth, u (M+1, s),
    t (M+1,) the MHE sample times, quad (M+1,) trapezoid weights of the loss window (zero
    outside it), seeds (S,)."""

    y: Array
    x: Array
    u: Array
    t: Array
    quad: Array
    seeds: Array


def trapezoid_weights(t, window: tuple[float, float]) -> np.ndarray:
    """w (M+1,) with sum_k w_k f(t_k) = the trapezoid integral of f over the samples of t
    in ``window`` (the samples ``jaxobs.metrics.l2_error`` uses)."""
    t = np.asarray(t, dtype=float)
    t0, t1 = map(float, window)
    if not t0 < t1:
        raise JaxobsError(f"window: expected (t0, t1) with t0 < t1, got {window!r}")
    tol = 1e-9 * max(1.0, abs(t1))
    idx = np.flatnonzero((t >= t0 - tol) & (t <= t1 + tol))
    if idx.size < 2:
        raise JaxobsError(
            f"window: {window!r} holds fewer than 2 MHE samples of the grid "
            f"[{t[0]:g}, {t[-1]:g}] s"
        )
    w = np.zeros_like(t)
    h = np.diff(t[idx])
    w[idx[:-1]] += 0.5 * h
    w[idx[1:]] += 0.5 * h
    return w


def mhe_data(scenario: Scenario, seeds, mhe_dt: float, window=DEFAULT_WINDOW) -> MHEData:
    """Simulate ``seeds`` (ints, seed s uses PRNGKey(s)) and keep every MHE sample."""
    tr = simulate(scenario, np.asarray(seeds))
    idx = mhe_sample_indices(tr.t, mhe_dt)
    t = np.asarray(tr.t)[idx]
    return MHEData(jnp.asarray(tr.y)[:, idx], jnp.asarray(tr.x)[:, idx], jnp.asarray(tr.u)[idx],
                   jnp.asarray(t), jnp.asarray(trapezoid_weights(t, window)), tr.seeds)


def l2_on_window(x, x_hat, quad):
    """Per-seed, per-state L2 error sqrt(sum_k quad_k e_k^2): x, x_hat (S, M+1, n) -> (S, n)."""
    return jnp.sqrt(jnp.sum(quad[None, :, None] * (x - x_hat) ** 2, axis=1))


def _mhe_grid(config: MHEConfig, n_samples: int) -> np.ndarray:
    return np.arange(n_samples) * config.mhe_dt


def _loss(log_w, config: MHEConfig, box: _ByIdentity, data: MHEData):
    cfg = with_log_weights(config, log_w)
    res = run_mhe_batched(cfg, box.obj, data.y, _mhe_grid(config, data.y.shape[1]), data.u)
    l2 = l2_on_window(data.x, res.x_hat, data.quad)
    return jnp.mean(jnp.sum(l2, axis=-1)), res.diagnostics


_loss_value_and_grad = mhe_jit(jax.value_and_grad(_loss, has_aux=True), static_argnums=2)


def loss_and_grad(log_w: dict, config: MHEConfig, system, data: MHEData):
    """((loss, MHEDiagnostics (S, M+1)), grad dict) of the Monte Carlo mean loss at log_w.

    loss = mean over the seeds of sum over the states of the L2 error on the window; the
    gradient (same keys and shapes as log_w) is the implicit derivative through every window.
    Jitted once per (config's static settings, system, shapes).
    """
    log_w = {k: jnp.asarray(log_w[k], dtype=jnp.float64) for k in KEYS}
    return _loss_value_and_grad(log_w, config, _ByIdentity(system), data)


# ---------------------------------------------------------------------------------------------
# held-out evaluation


def evaluate(log_w: dict, config: MHEConfig, system, data: MHEData,
             window=DEFAULT_WINDOW) -> dict:
    """Held-out errors of exp(log_w) on ``data`` with ``jaxobs.metrics.l2_error``.

    Returns {"l2_mean": (n,) per-state means over the finite seeds, "loss": mean of the
    per-seed sums over the states, "per_seed": (S, n), "diverged": count, "diverged_seeds",
    "convergence": ``convergence_statistics``}.
    """
    cfg = with_log_weights(config, log_w)
    t = np.asarray(data.t)
    res = run_mhe_batched(cfg, system, data.y, t, data.u)
    x, x_hat = np.asarray(data.x), np.asarray(res.x_hat)
    bad = diverged_seeds(x, x_hat)
    with np.errstate(invalid="ignore", over="ignore"):
        errs = l2_error(t, x, x_hat, window)
    good = errs[~bad]
    return {
        "l2_mean": good.mean(axis=0).tolist() if good.size else [float("nan")] * errs.shape[1],
        "loss": float(good.sum(axis=1).mean()) if good.size else float("nan"),
        "per_seed": errs.tolist(),
        "diverged": int(bad.sum()),
        "diverged_seeds": np.asarray(data.seeds)[bad].tolist(),
        "convergence": convergence_statistics(res.diagnostics),
    }


# ---------------------------------------------------------------------------------------------
# tuning


class StepReport(NamedTuple):
    """What the progress callback gets after each step: step (1-based), steps, the training
    loss before the step's update, and seconds since training started."""

    step: int
    steps: int
    loss: float
    seconds: float


class TuningResult(NamedTuple):
    """A tuning run: weights before/after, the loss history, held-out errors, timings.

    baseline / tuned: log-weight dicts; train_loss: (K+1,) the training loss after 0..K
    updates; test: {"baseline": evaluate(...), "tuned": evaluate(...)}; seconds: {"simulate",
    "train" (compile included), "test", "total"}; settings: what was run; stopped: None or why
    training stopped before the budget (a non-finite loss or gradient).
    """

    baseline: dict
    tuned: dict
    train_loss: list
    train_convergence: dict
    test: dict
    seconds: dict
    settings: dict
    stopped: str | None

    def to_json(self) -> dict:
        b, t = self.test["baseline"], self.test["tuned"]
        bb, tb = (np.asarray(r["per_seed"]).sum(axis=1) for r in (b, t))
        return {
            "baseline_weights": weights_json(self.baseline),
            "tuned_weights": weights_json(self.tuned),
            "tuned_log_weights": {k: np.asarray(v).tolist() for k, v in self.tuned.items()},
            "train_loss": self.train_loss,
            "test_l2": {"baseline": b["l2_mean"], "tuned": t["l2_mean"]},
            "test_loss": {"baseline": b["loss"], "tuned": t["loss"],
                          "reduction": 1.0 - t["loss"] / b["loss"],
                          "seeds_improved": int(np.sum(tb < bb)), "seeds": int(bb.size)},
            "test_loss_per_seed": {"baseline": bb.tolist(), "tuned": tb.tolist()},
            "test_diverged": {"baseline": b["diverged_seeds"], "tuned": t["diverged_seeds"]},
            "test_convergence": {"baseline": b["convergence"], "tuned": t["convergence"]},
            "train_convergence": self.train_convergence,
            "seconds": self.seconds,
            "settings": self.settings,
            "stopped": self.stopped,
        }


def _seed_array(name: str, seeds, start: int = 0) -> np.ndarray:
    """A count N (-> start..start+N-1) or a sequence of distinct non-negative ints."""
    if isinstance(seeds, (bool, np.bool_)):
        raise JaxobsError(f"{name}: expected a seed count or a sequence of ints, got {seeds!r}")
    if isinstance(seeds, (int, np.integer)):
        if seeds < 1:
            raise JaxobsError(f"{name}: expected at least 1 seed, got {seeds}")
        return np.arange(start, start + int(seeds))
    arr = np.asarray(seeds)
    if arr.ndim != 1 or arr.size < 1 or not np.issubdtype(arr.dtype, np.integer):
        raise JaxobsError(f"{name}: expected a seed count or a non-empty 1-d sequence of ints, "
                          f"got {seeds!r}")
    if np.any(arr < 0) or np.unique(arr).size != arr.size:
        raise JaxobsError(f"{name}: expected distinct non-negative seeds, got {arr.tolist()}")
    return arr


def split_seeds(train_seeds, test_seeds) -> tuple[np.ndarray, np.ndarray]:
    """Training and held-out seeds: counts give 0..N-1 and N..N+M-1; sequences must be
    disjoint (else a ``JaxobsError`` listing the shared seeds)."""
    train = _seed_array("train_seeds", train_seeds)
    start = int(train.max()) + 1 if isinstance(test_seeds, (int, np.integer)) else 0
    test = _seed_array("test_seeds", test_seeds, start)
    shared = np.intersect1d(train, test)
    if shared.size:
        raise JaxobsError(f"test_seeds: expected seeds disjoint from train_seeds, got "
                          f"{shared.size} shared: {shared[:10].tolist()}")
    return train, test


def _check_budget(steps, learning_rate):
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise JaxobsError(f"steps: expected an integer >= 1, got {steps!r}")
    if not (isinstance(learning_rate, (int, float, np.floating)) and np.isfinite(learning_rate)
            and learning_rate > 0):
        raise JaxobsError(f"learning_rate: expected a positive finite number, "
                          f"got {learning_rate!r}")


def tune_mhe(
    scenario: Scenario,
    config: MHEConfig | None = None,
    *,
    train_seeds: int | Sequence[int] = 16,
    test_seeds: int | Sequence[int] = 64,
    steps: int = 100,
    learning_rate: float = 0.5,
    window: tuple[float, float] = DEFAULT_WINDOW,
    optimizer: optax.GradientTransformation | None = None,
    progress: Callable[[StepReport], None] | None = None,
) -> TuningResult:
    """Tune the diagonal log-weights of ``config`` (default ``MHEConfig()``, the paper's) by
    ``steps`` updates of ``optimizer`` (default ``optax.adam(learning_rate)``) on the training
    seeds' mean loss, then evaluate both weight sets on the held-out seeds.

    Stops early (``stopped`` says so) if a loss or gradient is not finite; the tuned weights
    are then the last finite ones.
    """
    t_start = time.perf_counter()
    config = MHEConfig() if config is None else config
    system = scenario.system
    check_config(config, system)
    _check_budget(steps, learning_rate)
    train, test = split_seeds(train_seeds, test_seeds)
    if window[1] > scenario.t_final + 1e-9 or window[0] < 0:
        raise JaxobsError(f"window: expected a sub-interval of [0, {scenario.t_final:g}] s, "
                          f"got {window!r}")
    baseline = {k: jnp.asarray(v) for k, v in
                log_weights_of(config, system.n_states, system.n_outputs).items()}
    opt = optimizer if optimizer is not None else optax.adam(learning_rate)

    train_data = mhe_data(scenario, train, config.mhe_dt, window)
    test_data = mhe_data(scenario, test, config.mhe_dt, window)
    t_sim = time.perf_counter()

    params, state = baseline, opt.init(baseline)
    last = params  # the last weights with a finite loss and gradient
    history: list[float] = []
    worst_share = 1.0  # the smallest share of converged windows over the training evaluations
    stopped = None
    for k in range(steps + 1):
        (loss, diag), grad = loss_and_grad(params, config, system, train_data)
        loss = float(loss)
        finite = np.isfinite(loss) and all(bool(jnp.all(jnp.isfinite(g)))
                                           for g in grad.values())
        if not finite:
            stopped = f"non-finite training loss or gradient after {k} optimiser updates"
            params = last
            break
        history.append(loss)
        train_convergence = diag
        worst_share = min(worst_share, float(jnp.mean(diag.converged)))
        if k == steps:
            break
        if progress is not None:
            progress(StepReport(k + 1, steps, loss, time.perf_counter() - t_sim))
        last = params
        updates, state = opt.update(grad, state, params)
        params = optax.apply_updates(params, updates)
    t_train = time.perf_counter()

    result_test = {"baseline": evaluate(baseline, config, system, test_data, window),
                   "tuned": evaluate(params, config, system, test_data, window)}
    t_end = time.perf_counter()
    settings = {
        "mhe_dt": config.mhe_dt, "horizon": config.horizon, "arrival": config.arrival,
        "solver": config.solver, "tol": config.tol, "max_iters": config.max_iters,
        "window": list(map(float, window)), "steps": int(steps),
        "learning_rate": float(learning_rate),
        "optimizer": "adam" if optimizer is None else "custom",
        "train_seeds": train.tolist(), "test_seeds": test.tolist(),
        "scenario": {"dt": scenario.dt, "t_final": scenario.t_final, "noise": scenario.noise},
    }
    return TuningResult(
        baseline={k: np.asarray(v) for k, v in baseline.items()},
        tuned={k: np.asarray(v) for k, v in params.items()},
        train_loss=history,
        train_convergence=({**convergence_statistics(train_convergence),
                            "converged_share_min_over_steps": worst_share} if history else {}),
        test=result_test,
        seconds={"simulate": t_sim - t_start, "train": t_train - t_sim,
                 "test": t_end - t_train, "total": t_end - t_start},
        settings=settings,
        stopped=stopped,
    )


def loss_figure(result: TuningResult):
    """The training loss per step against the held-out baseline and tuned losses."""
    import matplotlib.pyplot as plt

    from jaxobs.study.figures import STYLE

    b, t = result.test["baseline"]["loss"], result.test["tuned"]["loss"]
    with plt.rc_context(STYLE):
        fig, ax = plt.subplots(figsize=(4.8, 3.2))
        ax.plot(np.arange(len(result.train_loss)), result.train_loss, color="tab:blue",
                marker="o" if len(result.train_loss) < 30 else None, markersize=3,
                label="training loss")
        ax.axhline(b, color="tab:red", linestyle="--", label=f"held-out, paper weights ({b:.3g})")
        ax.axhline(t, color="tab:green", linestyle="--", label=f"held-out, tuned ({t:.3g})")
        w = result.settings["window"]
        ax.set_xlabel("optimiser step [-]")
        ax.set_ylabel(f"sum of state L2 errors on {w[0]:g}-{w[1]:g} s")
        ax.set_title(f"MHE weight tuning (MHE dt = {result.settings['mhe_dt']:g} s)")
        ax.legend(loc="upper right")
    return fig


__all__ = [
    "KEYS",
    "MHEData",
    "StepReport",
    "TuningResult",
    "evaluate",
    "l2_on_window",
    "log_weights_of",
    "loss_and_grad",
    "loss_figure",
    "mhe_data",
    "split_seeds",
    "trapezoid_weights",
    "tune_mhe",
    "weights_json",
    "with_log_weights",
]
