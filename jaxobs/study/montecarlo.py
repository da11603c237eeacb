"""Monte Carlo studies: run an estimator over a simulated batch of seeds and summarize the errors.

    result = montecarlo("ekf", seeds=1000)               # the paper scenario, paper noise
    result["windows"]["5-15"]["median"]                  # per-state L2 error over 5..15 s

Estimators are looked up in ``ESTIMATORS``, a registry of name -> ``EstimatorEntry``. An entry's
``prepare(scenario, t, u, *, design, study, chunk, **options)`` builds (and compiles) the
estimator once and returns a ``Prepared``: ``run(y)`` maps measurements y (S, N+1, p) of at most
``chunk`` seeds to ``(t_hat (M,), x_hat (S, M, n))`` (the times it estimates at: the scenario
grid, or a coarser one), and ``extra`` records its settings. Every built-in entry takes the
options ``x0_hat`` (n,) (the start of every seed's estimate, default zero) and, except nlpv,
``P0`` (n, n) (the initial covariance; MHE's prior weight is its inverse).
``run_estimator_on_truth`` adds ``missing=True`` when y holds NaN (missing samples): every
built-in entry then skips them (the filters and nlpv by ``compiled_runner``'s mask, mhe by
``run_mhe_batched``'s).
``register_estimator`` adds one (the lead adds "mhe", "ukf", "iekf" this way) without touching
the rest of the study.

The built-in entries run the seeds-last fast path (``_batching.run.run_seeds_last``); every chunk is
padded to the same size so one compilation serves all, and each seed's numbers do not depend on
the chunking. Divergence (a seed whose estimate holds NaN or inf) is counted by
``metrics.error_summary`` and reported, never averaged in.

``montecarlo`` (``seed_errors``) runs ekf, ekf-cd, ukf and iekf on the paper convention's
Philox truth as one fused pass per chunk (``fused_errors``: truth, the seeds-last step and the
window errors in one scan over time, no trajectory held); ``fuse=False`` gives the three
separately timed steps, with the same numbers up to the order of the error sums' additions.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError, check_choice, steps_for
from jaxobs.study.designs import (  # noqa: F401  (kept importable from here)
    default_design,
    embedding_for,
    verify_design_for_run,
)

#: Default seeds per chunk: memory stays bounded (truth and estimates of 500 seeds x 15000 steps
#: are ~0.6 GB) and the batch is large enough for the per-step overhead of the Runge-Kutta paths
#: (on the 2-core CPU the EKF runs ~5% faster in chunks of 256, ekf-cd and nlpv ~30% slower;
#: ``benchmarks/ekf.py``).
DEFAULT_CHUNK = 500
#: Default seeds per local device of a fused run (``fused_errors``: no trajectory held, each
#: chunk is split over the devices by ``parallel.per_device``): the chunk is this times the
#: device count (``default_chunk``). Its working set is ~7.4 kB per seed (XLA's
#: ``memory_analysis`` of the arm's pass: 2.1 MB of temporaries for 250 seeds a device, 4.0 MB
#: for 500), so the chunk is set by speed, not memory: on the 2-core CPU 500 seeds a device
#: (``--chunk 1000``) ran the pass in 3.64 / 4.13 s against 4.34 / 4.40 s for 250 a device
#: (``benchmarks/montecarlo.py``); 4000 seeds, three interleaved pairs under load 2.7-3.3: 9.04,
#: 8.23, 4.87 s against 11.28, 10.12, 5.11 s. 1000 a device was not clearly faster (process
#: CPU per seed-step 150 vs 155 ns, medians of 12 chunks under load 4-5).
FUSED_CHUNK_PER_DEVICE = 500


class Prepared(NamedTuple):
    """A built estimator: ``run(y (S, N+1, p)) -> (t_hat (M,), x_hat (S, M, n))`` (numpy or a
    device array) and the settings to record in ``extra`` (``compile_seconds`` where it
    applies)."""

    run: Callable
    extra: dict


class EstimatorEntry(NamedTuple):
    """A registered estimator: ``prepare`` (module docstring), whether it needs a ``Design``,
    and a one-line description."""

    prepare: Callable
    needs_design: bool = False
    description: str = ""


ESTIMATORS: dict[str, EstimatorEntry] = {}


def register_estimator(name: str, prepare: Callable, *, needs_design: bool = False,
                       description: str = "") -> None:
    """Add (or replace) ``name`` in ``ESTIMATORS``."""
    ESTIMATORS[name] = EstimatorEntry(prepare, needs_design, description)


def _uses_input(u) -> bool:
    return u is not None and bool(np.any(np.asarray(u) != 0))


def compiled_runner(est, t, u, chunk: int, n_outputs: int, x0_hat=None, missing: bool = False):
    """``run_seeds_last`` of ``est`` compiled once for ``chunk`` seeds -> (run, seconds).

    ``x0_hat`` (n,): the estimate's start, the same for every seed (default zero).
    ``missing``: y will hold NaN (missing samples); then nothing is compiled here (seconds 0).

    ``run(y)`` takes up to ``chunk`` seeds, pads the batch with copies of its last seed (dropped
    again) and returns x_hat (S, N+1, n) as numpy. A NaN in y is a missing sample: such a batch
    runs ``run_seeds_last`` on the concrete y, which passes the NaNs as ``Observation.mask`` (the
    filter skips those outputs' updates; an estimator that cannot is refused), compiled on the
    first such batch (``_batching`` jits its scan). ``fallback_extra(est)`` is what to record
    of the parts that run under ``vmap``.
    """
    from jaxobs.estimators import run_seeds_last

    t = jnp.asarray(t)
    u_arg = None if u is None else jnp.asarray(u)
    x0 = None if x0_hat is None else np.asarray(x0_hat, dtype=float)
    from jaxobs.parallel import per_device, seed_sharding

    fn = jax.jit(lambda yy, tt, uu: per_device(  # each device its seeds
        lambda ys: run_seeds_last(est, ys, tt, uu, x0_hat=x0).x_hat, yy))

    sharding = seed_sharding(chunk)  # seeds split over local devices (None: one device)
    spec = jax.ShapeDtypeStruct((chunk, t.shape[0], n_outputs), jnp.float64, sharding=sharding)
    c0 = time.perf_counter()
    compiled = None if missing else fn.lower(spec, t, u_arg).compile()
    seconds = time.perf_counter() - c0

    def run(y):
        y = jnp.asarray(y, dtype=jnp.float64)
        k = y.shape[0]
        if k > chunk:
            raise JaxobsError(f"y: at most {chunk} seeds per call, got {k}")
        if y.shape[1:] != (t.shape[0], n_outputs):
            raise JaxobsError(f"y: expected shape (S, {t.shape[0]}, {n_outputs}), got "
                              f"{tuple(y.shape)}")
        if k < chunk:
            y = jnp.concatenate([y, jnp.broadcast_to(y[-1:], (chunk - k,) + y.shape[1:])])
        y = y if sharding is None else jax.device_put(y, sharding)
        if compiled is None or bool(jnp.isnan(y).any()):  # missing samples: the mask from y
            x_hat = jax.block_until_ready(run_seeds_last(est, y, t, u_arg, x0_hat=x0).x_hat)
        else:
            x_hat = jax.block_until_ready(compiled(y, t, u_arg))
        return x_hat if k == chunk else x_hat[:k]

    return run, seconds


def fallback_extra(est) -> dict:
    """{"fallback": [one line per part of the step run under vmap]}, or {} (``est.notes``)."""
    return {"fallback": list(est.notes)} if getattr(est, "notes", ()) else {}


# ------------------------------------------------------------------------------- built-ins


def filter_config(scenario, study, u, solver: str | None, substeps: int | None, P0=None,
                  scheme: str | None = None):
    """The filters' ``EKFConfig``: the study file's statistics or the scenario's noise model;
    the transition's scheme and substeps default to the scenario's (its truth's)."""
    from jaxobs.estimators import ekf as E
    from jaxobs.systems.model import is_discrete

    n, p = scenario.system.n_states, scenario.system.n_outputs
    solver = solver or "tsit5"
    scheme = getattr(scenario, "scheme", "euler") if scheme is None else scheme
    substeps = getattr(scenario, "substeps", 1) if substeps is None else substeps
    if study is not None:  # the study file's filter statistics (paper convention)
        c = study.ekf  # per step process_variance dt^2 (continuous), process_variance (discrete)
        scale = 1.0 if is_discrete(scenario.system) else scenario.dt
        return E.ekf_config(scenario.system, scenario.dt, c.process_variance * scale
                            * np.eye(n), c.measurement_variance * np.eye(p),
                            c.p0 * np.eye(n) if P0 is None else P0,
                            solver=solver, substeps=substeps, use_input=_uses_input(u),
                            scheme=scheme)
    Q, R = E.noise_statistics(scenario)
    if np.linalg.eigvalsh(R).min() <= 0:
        raise JaxobsError("the scenario's measurement noise covariance D Sigma D^T is singular "
                          "(one noise shared by all outputs): give the filter's R explicitly "
                          "(a study file's [ekf] table, or separate noise maps)")
    return E.ekf_config(scenario.system, scenario.dt, Q, R, P0, solver=solver,
                        substeps=substeps, use_input=_uses_input(u), scheme=scheme)


def _ekf_build(form: str):
    """The seeds-last EKF (``form`` "ekf" or "ekf-cd") for a scenario: (est, uses_input, the
    settings to record); the prepare below compiles it, the fused pass (``fused_errors``) runs
    its step inside the truth's scan."""
    def build(scenario, u, *, study=None, solver: str | None = None, substeps: int | None = None,
              P0=None, scheme: str | None = None, **unused):
        from jaxobs.estimators import ekf as E

        _no_options(unused, form)
        cfg = filter_config(scenario, study, u, solver, substeps, P0, scheme)
        make = E.ekf_seeds_last if form == "ekf" else E.ekf_cd_seeds_last
        est = make(scenario.system, cfg)
        extra = {"filter": {"form": "kalman-bucy" if form == "ekf" else "continuous-discrete",
                            "Q_intensity": cfg.Q.tolist(),
                            "Q_per_step": np.asarray(
                                E.process_covariance(scenario.system, cfg)).tolist(),
                            "R": cfg.R.tolist(), "P0": cfg.P0.tolist(),
                            **({"solver": cfg.solver, "substeps": cfg.substeps}
                               if form == "ekf-cd" else {}),
                            **({"scheme": cfg.scheme, "substeps": cfg.substeps}
                               if form == "ekf" and (cfg.scheme, cfg.substeps) != ("euler", 1)
                               else {})},
                 **fallback_extra(est)}
        return est, cfg.use_input, extra

    return build


def _prepare_of(build: Callable):
    """A registry ``prepare`` from a seeds-last builder: the estimator compiled for ``chunk``
    seeds (``compiled_runner``); ``prepare.build`` is the builder (``fusable``)."""
    def prepare(scenario, t, u, *, design=None, study=None, chunk=DEFAULT_CHUNK, x0_hat=None,
                missing: bool = False, **options):
        est, use_input, extra = build(scenario, u, study=study, **options)
        run, comp = compiled_runner(est, t, u if use_input else None, chunk,
                                    scenario.system.n_outputs, x0_hat, missing)
        return Prepared(lambda y: (t, run(y)), {**extra, "compile_seconds": comp})

    prepare.build = build
    return prepare


def _no_options(unused: dict, name: str) -> None:
    if unused:
        raise JaxobsError(f"{name}: unknown option(s) {', '.join(sorted(unused))}")


def _nlpv_prepare(scenario, t, u, *, design=None, study=None, chunk=DEFAULT_CHUNK,
                  solver: str = "tsit5", substeps: int = 1, scheduling: str = "propagated",
                  embedding=None, allow_unverified: bool = False, clip_theta: bool = True,
                  x0_hat=None, missing: bool = False, **unused):
    from jaxobs.estimators import nlpv as NL
    from jaxobs.systems.base import ControlAffineSystem

    _no_options(unused, "nlpv")
    if not isinstance(scenario.system, ControlAffineSystem):
        raise JaxobsError(f"nlpv: the NLPV observer needs a control-affine system "
                          f"(ControlAffineSystem), got a {type(scenario.system).__name__} "
                          "(use ekf, ekf-cd, iekf or ukf)")
    if design is None:
        raise JaxobsError("nlpv: a design is required (jaxobs.design.io.load_design, or "
                          "study.montecarlo.default_design())")
    clip = None
    if clip_theta and design.theta_bounds and embedding is None:
        clip = np.array([design.theta_bounds[n] for n in design.theta_names])
    emb = embedding_for(scenario.system, clip_box=clip) if embedding is None else embedding
    design, record = verify_design_for_run(design, emb, scenario,
                                           allow_unverified=allow_unverified)
    if record["warnings"]:
        print(f"jaxobs: warning: running an unchecked design: {'; '.join(record['warnings'])}",
              file=sys.stderr)
    cfg = NL.nlpv_config(scenario.dt, solver=solver, substeps=substeps, scheduling=scheduling)
    use_input = _uses_input(u)
    est = NL.nlpv_observer_seeds_last(emb, design, cfg, use_input=use_input)
    run, comp = compiled_runner(est, t, u if use_input else None, chunk,
                                scenario.system.n_outputs, x0_hat, missing)
    extra = {"observer": {"solver": solver, "substeps": substeps, "scheduling": scheduling,
                          "theta": ("theta(y) clipped into the design's box" if clip is not None
                                    else "theta(y)" if embedding is None else "given embedding"),
                          "injection": "backward Euler"},
             "design": record, "compile_seconds": comp, **fallback_extra(est)}
    return Prepared(lambda y: (t, run(y)), extra)


register_estimator("ekf", _prepare_of(_ekf_build("ekf")),
                   description="continuous-time (Kalman-Bucy) EKF, Euler transition")
register_estimator("ekf-cd", _prepare_of(_ekf_build("ekf-cd")),
                   description="continuous-discrete EKF, diffrax moment ODEs between samples")
register_estimator("nlpv", _nlpv_prepare, needs_design=True,
                   description="NLPV observer with L(theta) from a Theorem 1 design")


def prepare_estimator(name: str, scenario, t, u=None, *, design=None, study=None,
                      chunk: int = DEFAULT_CHUNK, **options) -> Prepared:
    """Build the registered estimator ``name`` for ``scenario`` on the grid t (and input u)."""
    check_choice("estimator", name, tuple(ESTIMATORS))
    entry = ESTIMATORS[name]
    if entry.needs_design and design is None:
        raise JaxobsError(f"estimator {name!r}: needs a design (--design design.json)")
    if int(chunk) != chunk or chunk < 1:
        raise JaxobsError(f"chunk: expected a positive integer, got {chunk!r}")
    return entry.prepare(scenario, t, u, design=design, study=study, chunk=int(chunk),
                         **options)


def run_estimator_on_truth(name: str, scenario, t, y, u=None, *, design=None, study=None,
                           chunk: int | None = DEFAULT_CHUNK,
                           progress: Callable[[int, int], None] | None = None, chunk_ids=None,
                           **options):
    """Run the registered estimator ``name`` on measurements y (S, N+1, p) of ``scenario``.

    Returns (t_hat (M,), x_hat (S, M, n) numpy, extra dict with ``estimator_seconds``).
    ``study`` (a ``StudyConfig``) supplies settings such as the EKF's noise statistics;
    ``options`` go to the estimator; ``progress(done, total)`` after each chunk of seeds.
    ``chunk_ids``: run only these chunks (y[c*chunk:(c+1)*chunk]; default all); then x_hat is a
    list, one array per chunk run (``parallel.gather_chunks``).
    """
    y = jnp.asarray(y)
    if y.ndim != 3:
        raise JaxobsError(f"y: expected shape (S, N+1, p), got {tuple(y.shape)}")
    n_seeds = y.shape[0]
    chunk = n_seeds if chunk is None else min(int(chunk), n_seeds)
    if bool(jnp.isnan(y).any()):  # missing samples (module docstring)
        options["missing"] = True
    prepared = prepare_estimator(name, scenario, t, u, design=design, study=study, chunk=chunk,
                                 **options)
    parts, seconds, t_hat, done = [], 0.0, None, 0
    everything = chunk_ids is None
    chunk_ids = range(-(-n_seeds // chunk)) if everything else chunk_ids
    total = sum(len(range(c * chunk, min((c + 1) * chunk, n_seeds))) for c in chunk_ids)
    for c in chunk_ids:
        r0 = time.perf_counter()
        t_hat, x_hat = prepared.run(y[c * chunk:(c + 1) * chunk])
        seconds += time.perf_counter() - r0
        parts.append(np.asarray(x_hat))
        done += parts[-1].shape[0]
        if progress is not None:
            progress(done, total)
    x_hat = np.concatenate(parts) if everything else parts
    return t_hat, x_hat, {**prepared.extra, "estimator_seconds": seconds}


def default_windows(t_final: float) -> tuple[tuple[float, float], ...]:
    """(0, T) and, when T > 5, (5, T): the paper's 0..15 s and 5..15 s for T = 15."""
    return ((0.0, t_final), (5.0, t_final)) if t_final > 5.0 else ((0.0, t_final),)


def seed_errors(estimator: str, scenario, seed_ids, windows, *, design=None, chunk: int,
                progress: Callable[[int, int], None] | None = None, trajectories=(),
                chunk_ids=None, fuse: bool = True, **options) -> dict[str, Any]:
    """Per-seed L2 errors of ``estimator`` on the seeds ``seed_ids`` of ``scenario``, streamed.

    Per chunk of ``chunk`` seeds (the last one padded with its last seed, so everything compiles
    once): simulate the truth, run the estimator, and reduce each window's squared errors on
    device (``metrics.window_errors``); only (chunk, W, n) errors leave the chunk. Returns
    {errors (S, W, n), diverged (S,) bool, extra (the estimator's settings), simulate_seconds,
    estimator_seconds, metrics_seconds, compile_seconds, trajectories {seed: (t_hat, x (M, n),
    x_hat (M, n))} for the seeds listed in ``trajectories``}. ``progress(done, total)`` is
    called with done = 0 before the estimator compiles, then after every chunk.
    ``chunk_ids``: run only these chunks (seed_ids[c*chunk:(c+1)*chunk]; default all); then
    "errors" and "diverged" are lists, one array per chunk run (``parallel.gather_chunks``).
    With ``fuse`` (default) and a ``fusable`` run, each chunk is one pass (``fused_errors``):
    then "pass_seconds" holds its time, truth, estimator and errors together, and the estimator,
    simulation and metrics seconds are None (they are not separable).
    """
    from jaxobs.metrics import window_errors, window_weights
    from jaxobs.simulate import simulate

    seed_ids = np.asarray(seed_ids, dtype=np.int64)
    everything = chunk_ids is None
    if everything:
        chunk_ids = range(-(-len(seed_ids) // chunk))
    total = sum(len(seed_ids[c * chunk:(c + 1) * chunk]) for c in chunk_ids)
    if fuse and fusable(estimator, scenario, trajectories):
        return _seed_errors_fused(estimator, scenario, seed_ids, windows, chunk, progress,
                                  chunk_ids, everything, total, options)
    keep = {int(s) for s in trajectories}
    errors, bad, kept = [], [], {}
    sim_s = est_s = met_s = 0.0
    prepared = weights = idx = None
    done = 0
    for c in chunk_ids:
        ids = seed_ids[c * chunk:(c + 1) * chunk]
        k = len(ids)
        s0 = time.perf_counter()
        traj = simulate(scenario, np.concatenate([ids, np.full(chunk - k, ids[-1])]))
        traj.y.block_until_ready()
        sim_s += time.perf_counter() - s0
        if prepared is None:
            if progress is not None:
                progress(0, total)
            prepared = prepare_estimator(estimator, scenario, traj.t, traj.u, design=design,
                                         chunk=chunk, **options)
        r0 = time.perf_counter()
        t_hat, x_hat = prepared.run(traj.y)
        est_s += time.perf_counter() - r0
        m0 = time.perf_counter()
        if weights is None:
            t_np, t_hat = np.asarray(traj.t), np.asarray(t_hat)
            idx = np.searchsorted(t_np, t_hat - 1e-12)
            idx = None if np.array_equal(idx, np.arange(len(t_np))) else jnp.asarray(idx)
            weights = window_weights(t_hat, windows)
        x = traj.x if idx is None else traj.x[:, idx]
        l2, div = window_errors(weights, x, x_hat)
        errors.append(np.asarray(l2)[:k])
        bad.append(np.asarray(div)[:k])
        for i in np.flatnonzero(np.isin(ids, list(keep))):
            kept[int(ids[i])] = (np.asarray(t_hat), np.asarray(x[i]), np.asarray(x_hat[i]))
        met_s += time.perf_counter() - m0
        done += k
        if progress is not None:
            progress(done, total)
    if prepared is None:  # no chunk here (a process of a run with fewer chunks than processes)
        prepared = prepare_estimator(estimator, scenario, scenario.times, scenario.inputs(),
                                     design=design, chunk=chunk, **options)
    extra = dict(prepared.extra)
    comp_s = extra.pop("compile_seconds", 0.0)
    if everything:
        errors, bad = np.concatenate(errors), np.concatenate(bad)
    return {"errors": errors, "diverged": bad, "extra": extra, "seeds_run": total,
            "simulate_seconds": sim_s, "estimator_seconds": est_s, "metrics_seconds": met_s,
            "compile_seconds": comp_s, "trajectories": kept, "pass_seconds": None}


def _seed_errors_fused(estimator, scenario, seed_ids, windows, chunk, progress, chunk_ids,
                       everything, total, options) -> dict[str, Any]:
    """``seed_errors`` by ``fused_errors``: one pass per chunk."""
    if progress is not None:
        progress(0, total)
    run, extra, comp_s = fused_errors(estimator, scenario, chunk, windows, **options)
    errors, bad, pass_s, done = [], [], 0.0, 0
    for c in chunk_ids:
        ids = seed_ids[c * chunk:(c + 1) * chunk]
        r0 = time.perf_counter()
        l2, div = run(ids)
        pass_s += time.perf_counter() - r0
        errors.append(l2)
        bad.append(div)
        done += len(ids)
        if progress is not None:
            progress(done, total)
    if everything:
        errors, bad = np.concatenate(errors), np.concatenate(bad)
    return {"errors": errors, "diverged": bad, "extra": {**extra, "fused": True},
            "seeds_run": total, "simulate_seconds": None, "estimator_seconds": None,
            "metrics_seconds": None, "compile_seconds": comp_s, "trajectories": {},
            "pass_seconds": pass_s}


def fusable(estimator: str, scenario, trajectories=()) -> bool:
    """Whether ``seed_errors`` runs ``estimator`` in one pass with the truth (``fused_errors``):
    a registered entry built from a seeds-last builder (ekf, ekf-cd, ukf, iekf, unless
    replaced), a scenario on the truth's fast path (``simulate.has_fast_path``: the paper
    convention with Philox noise, a control-affine system, one Euler step per sample), no
    trajectories kept."""
    from jaxobs.simulate import has_fast_path

    entry = ESTIMATORS.get(estimator)
    return (entry is not None and getattr(entry.prepare, "build", None) is not None
            and has_fast_path(scenario) and not tuple(trajectories))


def _fused_pass(scenario, key, maps, est, x0_hat, u, weights, covering):
    """Truth, estimator and window errors of one chunk in one scan over time (``fused_errors``):
    (l2 (S, W, n), diverged (S,)). ``u`` (N+1, s) or None (no input term); ``weights`` (W, N+1);
    ``covering``: a window weighing every sample (its finiteness gives the flags) or None."""
    from jaxobs.estimators.base import Observation
    from jaxobs.simulate import NOISE_BLOCK, block_keys, block_pairs, euler_step

    sys = scenario.system
    n_seeds = key[0].shape[0]
    n, q = sys.n_states, sys.n_noises
    n1 = scenario.n_steps + 1
    T = min(NOISE_BLOCK, n1)
    blocks = -(-n1 // T)
    pad = blocks * T - n1  # steps past the end in the last block: run, never counted
    t = scenario.times
    t = jnp.concatenate([t, t[-1] + scenario.dt * jnp.arange(1, pad + 1)])
    u_all = scenario.inputs()
    u_all = jnp.concatenate([u_all, jnp.broadcast_to(u_all[-1:], (pad, u_all.shape[1]))])
    weights = jnp.concatenate([jnp.asarray(weights), jnp.zeros((weights.shape[0], pad))], axis=1)
    valid = jnp.arange(blocks * T) < n1
    truth = euler_step(scenario, maps, n_seeds)
    n_pairs = -(-q // 2)

    def step(carry, inp):
        x, state, acc, tot = carry
        zp, tk, uk, wk, ok = inp
        x_next, y = truth(x, zp, uk)
        state, out = est.step(state, Observation(tk, y, None if u is None else uk))
        e2 = (x - out.x_hat) ** 2  # (n, S)
        acc = jnp.where(ok, acc + wk[:, None, None] * e2[None], acc)
        if tot is not None:
            tot = jnp.where(ok, tot + jnp.sum(e2, axis=0), tot)
        return (x_next, state, acc, tot), None

    tiled = block_keys(key, T)

    def body(carry, inp):
        b, tb, ub, wb, vb = inp
        pairs = [zp.reshape(T, n_seeds) for zp in block_pairs(tiled, b * T, n_pairs)]
        carry, _ = jax.lax.scan(step, carry, (pairs, tb, ub, wb, vb))
        return carry, None

    x0 = jnp.broadcast_to(scenario.x0[:, None], (n, n_seeds))
    acc0 = jnp.zeros((weights.shape[0], n, n_seeds))
    tot0 = None if covering is not None else jnp.zeros(n_seeds)
    carry = (x0, est.init(x0_hat, n_seeds), acc0, tot0)
    split = (t.reshape(blocks, T), u_all.reshape(blocks, T, -1),
             weights.T.reshape(blocks, T, -1), valid.reshape(blocks, T))
    carry, _ = jax.lax.scan(body, carry, (jnp.arange(blocks), *split))
    _, _, acc, tot = carry
    l2 = jnp.transpose(jnp.sqrt(acc), (2, 0, 1))  # (S, W, n)
    if covering is None:
        return l2, ~jnp.isfinite(tot)
    return l2, ~jnp.all(jnp.isfinite(l2[:, covering]), axis=-1)


def fused_errors(estimator: str, scenario, chunk: int, windows, *, study=None, x0_hat=None,
                 **options):
    """The estimator ``estimator`` (a ``fusable`` entry) compiled into one pass with the truth:
    returns (run, extra, compile seconds), ``run(ids)`` -> (l2 (k, W, n), diverged (k,)) numpy
    for at most ``chunk`` seed ids (padded with the last one).

    Each block of ``simulate.NOISE_BLOCK`` steps draws its noise, then every step advances the
    truth (``simulate.euler_step``: the same operations as ``simulate``), runs the estimator's
    seeds-last step on its output and adds the step's squared errors, weighted as in
    ``metrics.window_weights``, to per-seed sums: no (S, N+1, .) array is ever held, and the
    numbers are those of simulate + estimator + ``metrics.window_errors`` up to the order of the
    additions of the sums. With several local devices each runs its share of the chunk's seeds
    (``parallel.per_device``; ``jaxobs montecarlo --cpu-devices``).
    """
    from jaxobs.estimators.base import check_x0
    from jaxobs.metrics import window_weights
    from jaxobs.parallel import per_device, shard_seeds
    from jaxobs.random import seed_key
    from jaxobs.simulate import grid_of, noise_maps

    t, u = grid_of(scenario)
    build = ESTIMATORS[estimator].prepare.build
    est, use_input, extra = build(scenario, u, study=study, **options)
    x0 = check_x0(est, np.zeros(est.n_states) if x0_hat is None else x0_hat)
    w = window_weights(np.asarray(t), windows)
    covering = next((i for i in range(w.shape[0]) if np.all(w[i] > 0)), None)
    maps = noise_maps(scenario)
    u_arg = u if use_input else None

    @eqx.filter_jit
    def fn(scenario, key, maps, est, x0, u_arg, w, covering):  # each device its seeds
        return per_device(lambda k: _fused_pass(scenario, k, maps, est, x0, u_arg, w, covering),
                          key)

    def keys(ids):  # the key words from the host: placing numpy on the seed mesh compiles
        return shard_seeds(tuple(np.asarray(k) for k in seed_key(ids)))  # nothing (a device
        # array's reshard compiled a slicing program, 0.05-0.18 s)

    key0 = keys(np.zeros(chunk, dtype=np.int64))
    c0 = time.perf_counter()
    compiled = fn.lower(scenario, key0, maps, est, x0, u_arg, w, covering).compile()
    seconds = time.perf_counter() - c0

    def run(ids):
        ids = np.asarray(ids, dtype=np.int64)
        k = len(ids)
        if k > chunk:
            raise JaxobsError(f"ids: at most {chunk} seeds per call, got {k}")
        padded = np.concatenate([ids, np.full(chunk - k, ids[-1])])
        l2, bad = jax.block_until_ready(
            compiled(scenario, keys(padded), maps, est, x0, u_arg, w, covering))
        return np.asarray(l2)[:k], np.asarray(bad)[:k]

    return run, extra, seconds


#: a rough cost for the time estimate of ``check_size`` (the EKF's streamed run, truth
#: included, on one CPU core), ns per seed-step
NS_PER_SEED_STEP_GUESS = 300.0
#: runs longer than this get a warning with their estimated time
WARN_SECONDS = 3600.0


def chunk_bytes(scenario, chunk: int) -> int:
    """Working set of one chunk of the streamed run: the truth (x, y) and the scan's block
    buffers, the estimate x_hat and its copy, all (chunk, N+1, .) float64."""
    from jaxobs.memory import trajectory_bytes

    n, p = scenario.system.n_states, scenario.system.n_outputs
    return trajectory_bytes(chunk, scenario.n_steps + 1, 2 * (n + p) + 2 * n, copies=1)


def fused_chunk_bytes(scenario, chunk: int, n_windows: int) -> int:
    """Working set of one chunk of the fused pass (``fused_errors``), an upper bound: a block of
    ``simulate.NOISE_BLOCK`` steps of noise and the step's temporaries, 2 (n + p + q) float64
    per seed and step of the block (12 kB a seed for the arm; XLA's ``memory_analysis``: 7.4),
    and twice the grid, input and window weights (N+1 samples)."""
    from jaxobs.memory import F64
    from jaxobs.simulate import NOISE_BLOCK

    sys = scenario.system
    n1 = scenario.n_steps + 1
    width = sys.n_states + sys.n_outputs + sys.n_noises
    return (int(chunk) * min(NOISE_BLOCK, n1) * 2 * width * F64
            + 2 * n1 * (1 + sys.n_inputs + int(n_windows)) * F64)


def default_chunk(estimator: str, scenario, seeds: int, *, fuse: bool = True,
                  trajectories=()) -> int:
    """The chunk ``montecarlo`` (and ``jaxobs montecarlo``) runs when none is given: for a fused
    run (``fuse`` and ``fusable``) at most ``FUSED_CHUNK_PER_DEVICE`` seeds per local device,
    the seeds shared evenly by as few chunks as that allows and each chunk a multiple of the
    device count (every chunk is padded to the one compiled size: 4500 seeds on 2 devices run
    as 5 chunks of 900, not 1000 + 500 padded), otherwise ``DEFAULT_CHUNK`` (trajectories held:
    ``chunk_bytes``), at most ``seeds``."""
    seeds = int(seeds)
    if not (fuse and fusable(estimator, scenario, trajectories)):
        return min(DEFAULT_CHUNK, seeds)
    devices = jax.local_device_count()
    n_chunks = -(-seeds // (FUSED_CHUNK_PER_DEVICE * devices))
    return -(-seeds // (n_chunks * devices)) * devices


def check_size(scenario, seeds: int, chunk: int, n_windows: int, *, names=None,
               warn: Callable[[str], None] | None = None, fused: bool = False) -> None:
    """Refuse before any work a run whose chunk or per-seed errors do not fit in memory (one
    line naming the argument: ``names`` maps "seeds", "chunk", "t_final" to what the user typed,
    e.g. CLI flags), and ``warn`` (a message) when it would take more than ``WARN_SECONDS``.
    ``fused``: the run is one fused pass per chunk (``fused_chunk_bytes``, no trajectory)."""
    from jaxobs.memory import check_fits

    names = {"seeds": "seeds", "chunk": "chunk", "t_final": "t_final", **(names or {})}
    n = scenario.system.n_states
    chunk = min(int(chunk), int(seeds))
    steps = scenario.n_steps
    size = ((lambda c: fused_chunk_bytes(scenario, c, n_windows)) if fused
            else (lambda c: chunk_bytes(scenario, c)))
    check_fits(size(1), names["t_final"], scenario.t_final,
               f"hold even one seed's {'pass' if fused else 'trajectory'} of {steps} steps")
    check_fits(size(chunk), names["chunk"], chunk,
               f"hold a chunk of {chunk} seeds x {steps} steps",
               f"use a smaller {names['chunk']}")
    check_fits(int(seeds) * (n_windows * n * 8 + 1), names["seeds"], seeds,
               f"keep {n_windows} x {n} errors per seed")
    seconds = int(seeds) * steps * NS_PER_SEED_STEP_GUESS * 1e-9
    if warn is not None and seconds > WARN_SECONDS:
        warn(f"{seeds} seeds x {steps} steps = {seeds * steps:.3g} seed-steps: about "
             f"{seconds / 3600:.3g} hours at ~{NS_PER_SEED_STEP_GUESS:.0f} ns per seed-step")


def montecarlo(
    estimator: str,
    *,
    seeds: int = 1000,
    scenario=None,
    dt: float = 0.001,
    t_final: float = 15.0,
    noise: str = "paper",
    noise_maps: str | None = None,
    variance: float = 0.1,
    design=None,
    windows=None,
    chunk: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    per_seed: bool = False,
    trajectories=(),
    fuse: bool = True,
    **options,
) -> dict[str, Any]:
    """Simulate ``seeds`` seeds, run ``estimator`` on them, and summarize: the JSON fields.

    The scenario is ``scenario`` or ``paper_scenario(noise, dt, t_final, noise_maps, variance)``
    with noise maps "separate" (process and measurement noise apart, the paper's EKF section)
    for every estimator unless given. Seeds are simulated, estimated and reduced to per-seed errors
    ``chunk`` at a time (``seed_errors``: memory bounded by the chunk, whatever the seed count;
    the numbers depend on it only to rounding; default ``default_chunk``: 500 seeds per local
    device for a fused run, 500 otherwise). Returns {estimator, seeds, dt, t_final, noise,
    noise_maps, generator, windows {label: {mean, std, median (n,), ...}}, diverged, diverged_seeds,
    wall_seconds, ns_per_seed_step (estimator time only, compilation excluded; for a fused run,
    ``fuse`` and ``fusable``, the one pass of truth, estimator and errors: "pass_seconds", with
    estimator_seconds None), ...}; with
    ``per_seed`` also "per_seed": {seeds (S,), windows [labels], errors (S, W, n), diverged (S,)}
    (numpy, not JSON), and with ``trajectories`` (seed ids) "trajectories" from ``seed_errors``.
    """
    from jaxobs.metrics import seed_statistics, window_label
    from jaxobs.simulate import paper_scenario

    w0 = time.perf_counter()
    check_choice("estimator", estimator, tuple(ESTIMATORS))
    if int(seeds) != seeds or seeds < 1:
        raise JaxobsError(f"seeds: expected a positive integer, got {seeds!r}")
    if chunk is not None and (int(chunk) != chunk or chunk < 1):
        raise JaxobsError(f"chunk: expected a positive integer, got {chunk!r}")
    if scenario is None:
        if noise_maps is None:  # one truth for every estimator (the design must match it)
            noise_maps = "separate"
        scenario = paper_scenario(noise=noise, dt=dt, t_final=t_final, noise_maps=noise_maps,
                                  variance=variance)
    n_steps = steps_for(scenario.dt, scenario.t_final)
    windows = default_windows(scenario.t_final) if windows is None else tuple(windows)
    labels = [window_label(w) for w in windows]
    fused = fuse and fusable(estimator, scenario, trajectories)
    chunk = (default_chunk(estimator, scenario, seeds, fuse=fuse, trajectories=trajectories)
             if chunk is None else min(int(chunk), int(seeds)))
    check_size(scenario, seeds, chunk, len(windows), fused=fused)
    from jaxobs.parallel import gather_chunks, process_chunks

    n_chunks = -(-int(seeds) // chunk)
    mine = process_chunks(n_chunks)  # all chunks in one process (parallel module docstring)
    run = seed_errors(estimator, scenario, np.arange(int(seeds)), windows, design=design,
                      chunk=chunk, progress=progress, trajectories=trajectories,
                      chunk_ids=mine, fuse=fuse, **options)
    n = scenario.system.n_states
    errors = gather_chunks(run["errors"], n_chunks, (len(windows), n))
    diverged = gather_chunks(run["diverged"], n_chunks, dtype=bool)
    out_windows = {lab: seed_statistics(errors[:, i], diverged).to_json()
                   for i, lab in enumerate(labels)}
    est_s = run["estimator_seconds"]
    timed = est_s if est_s is not None else run["pass_seconds"]
    result = {
        "estimator": estimator,
        "seeds": int(seeds),
        "dt": scenario.dt,
        "t_final": scenario.t_final,
        "noise": scenario.noise,
        "noise_maps": "shared" if scenario.system.n_noises == 1 else "separate",
        "variance": float(np.asarray(scenario.noise_cov).max()),
        "generator": "threefry" if scenario.noise == "sde" else scenario.generator,
        "windows": out_windows,
        "diverged": int(diverged.sum()),
        "diverged_seeds": np.flatnonzero(diverged).tolist(),
        "wall_seconds": time.perf_counter() - w0,
        "ns_per_seed_step": timed / (max(run["seeds_run"], 1) * n_steps) * 1e9,
        "estimator_seconds": est_s,
        "pass_seconds": run["pass_seconds"],
        "compile_seconds": run["compile_seconds"],
        "simulate_seconds": run["simulate_seconds"],
        "metrics_seconds": run["metrics_seconds"],
        "chunk": chunk,
        "processes": jax.process_count(),
        "state_names": list(scenario.system.state_names),
        **run["extra"],
    }
    if per_seed:
        result["per_seed"] = {"seeds": np.arange(int(seeds)), "windows": labels,
                              "errors": errors, "diverged": diverged}
    if trajectories:
        result["trajectories"] = run["trajectories"]
    return result


# ------------------------------------------------------------------ UKF, iterated EKF, MHE


def _filter_build(form: str):
    """UKF / iterated EKF builders (``_ekf_build``): the EKF's noise statistics, their seeds-last
    layouts."""

    def build(scenario, u, *, study=None, iterations: int = 2, P0=None,
              scheme: str | None = None, substeps: int | None = None, **unused):
        from jaxobs.estimators import ekf as E
        from jaxobs.estimators import iekf as IE
        from jaxobs.estimators import ukf as UK

        _no_options(unused, form)
        cfg = filter_config(scenario, study, u, None, substeps, P0, scheme)
        if form == "ukf":
            est = UK.ukf_seeds_last(scenario.system, cfg)
            settings = {"form": "ukf", **UK.UKFParams()._asdict()}
        else:
            est = IE.iekf_seeds_last(scenario.system, cfg, iterations)
            settings = {"form": "iekf", "iterations": iterations}
        extra = {"filter": {**settings, "Q_per_step": np.asarray(
                                E.process_covariance(scenario.system, cfg)).tolist(),
                            "R": cfg.R.tolist(), "P0": cfg.P0.tolist(),
                            **({"scheme": cfg.scheme, "substeps": cfg.substeps}
                               if (cfg.scheme, cfg.substeps) != ("euler", 1) else {})},
                 **fallback_extra(est)}
        return est, cfg.use_input, extra

    return build


def mhe_config_for(study=None, *, mhe_dt: float = 0.05, horizon: int | None = None, **kw):
    """An ``MHEConfig`` from a study's [mhe] table (or the MHE defaults) at ``mhe_dt``."""
    from jaxobs.estimators.mhe import MHEConfig

    if study is not None:
        m = study.mhe
        kw = {"arrival_weight": m.arrival_weight, "process_weight": m.process_weight,
              "measurement_weight": m.measurement_weight, "prior_weight": m.prior_weight,
              **({"max_iters": m.max_iters} if m.max_iters else {}), **kw}
        horizon = m.horizon if horizon is None else horizon
    return MHEConfig(mhe_dt=mhe_dt, horizon=10 if horizon is None else horizon, **kw)


#: MHE weightings: the scenario's noise model (default everywhere) or the paper's printed weights.
MHE_WEIGHTINGS = ("noise-model", "paper")


def check_mhe_horizon(horizon: int, mhe_dt: float, dt: float, t_final: float, *,
                      names=("horizon", "mhe_dt")) -> None:
    """Raise unless a window of ``horizon`` MHE steps of ``mhe_dt`` fits the data (0..t_final)."""
    samples = int(np.floor(t_final / mhe_dt + 1e-9)) + 1
    if int(horizon) != horizon or horizon < 1:
        raise JaxobsError(f"{names[0]}: expected a positive integer, got {horizon!r}")
    if horizon + 1 > samples:
        raise JaxobsError(f"{names[0]}: a window of {horizon} steps of {names[1]} = {mhe_dt:g} s "
                          f"needs {horizon + 1} samples, the data (t_final {t_final:g} s) has "
                          f"{samples}")


def _mhe_prepare(scenario, t, u, *, design=None, study=None, chunk=DEFAULT_CHUNK,
                 mhe_dt: float | None = None, horizon: int | None = None,
                 weighting: str | None = None, x0_hat=None, P0=None, missing: bool = False,
                 **options):
    from jaxobs.estimators.mhe import (
        convergence_statistics,
        mhe_jit,
        mhe_sample_indices,
        run_mhe_batched,
        solver_summary,
    )
    from jaxobs.systems.model import is_discrete

    if mhe_dt is None:  # a discrete-time model steps once per sample
        mhe_dt = scenario.dt if is_discrete(scenario.system) else 0.05

    if P0 is not None:  # the full-information prior's weight is the inverse covariance
        options["prior_weight"] = np.linalg.inv(np.asarray(P0, dtype=float))
    if weighting is None:
        weighting = study.mhe.weighting if study is not None else "noise-model"
    check_choice("weighting", weighting, MHE_WEIGHTINGS)
    if horizon is None:
        horizon = study.mhe.horizon if study is not None else 10
    check_mhe_horizon(horizon, mhe_dt, scenario.dt, scenario.t_final)
    if weighting == "noise-model":
        from jaxobs.estimators.mhe import noise_model_config

        config = noise_model_config(scenario, mhe_dt, horizon=horizon, **options)
    else:
        config = mhe_config_for(study, mhe_dt=mhe_dt, horizon=horizon, **options)
    t_np = np.asarray(t)
    t_hat = t_np[mhe_sample_indices(t_np, config.mhe_dt)]
    u_arg = None if not _uses_input(u) else jnp.asarray(u)
    x0 = None if x0_hat is None else np.asarray(x0_hat, dtype=float)
    run_jit = mhe_jit(lambda yy, mm: run_mhe_batched(config, scenario.system, yy, t_np, u_arg,
                                                     x0, mask=mm))
    diags = []
    extra = {"mhe": {"weighting": weighting, "mhe_dt": config.mhe_dt, "horizon": config.horizon,
                     "solver": config.solver, "max_iters": config.max_iters, "tol": config.tol,
                     "discretisation": config.discretisation, "arrival": config.arrival,
                     "weights": {k: np.asarray(v).tolist()
                                 for k, v in config.log_weights().items()},
                     "weights_are": "log-diagonals"}}

    def run(y):
        y = jnp.asarray(y, dtype=jnp.float64)
        k = y.shape[0]
        if k < chunk:  # pad to the compiled size
            y = jnp.concatenate([y, jnp.broadcast_to(y[-1:], (chunk - k,) + y.shape[1:])])
        nan = jnp.isnan(y) if missing else None
        gaps = nan is not None and bool(nan.any())  # the mask only where there are gaps
        res = jax.block_until_ready(run_jit(jnp.where(nan, 0.0, y) if gaps else y,
                                            ~nan if gaps else None))
        diags.append(jax.tree_util.tree_map(lambda a: np.asarray(a)[:k], res.diagnostics))
        joined = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *diags)
        extra["convergence"] = convergence_statistics(joined)
        extra["solver"] = solver_summary(config, extra["convergence"])
        return t_hat, np.asarray(res.x_hat)[:k]

    return Prepared(run, extra)


register_estimator("ukf", _prepare_of(_filter_build("ukf")),
                   description="unscented Kalman filter (additive noise), the EKF's statistics")
register_estimator("iekf", _prepare_of(_filter_build("iekf")),
                   description="iterated EKF (Gauss-Newton update), the EKF's statistics")
register_estimator("mhe", _mhe_prepare,
                   description="moving horizon estimation, batched Gauss-Newton windows")
