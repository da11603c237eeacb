"""One table: each jaxobs estimator beside the peer a user would reach for, measured in this run.

    python benchmarks/run_all.py [--seeds 1000] [--steps 2000] [--peer-steps 500]
                                 [--peer-seeds 10] [--mhe-seeds 100] [--mhe-steps 100]
                                 [--repeats 3] [--only ekf,ukf,iekf,nlpv,mhe,design]
                                 [--default-allocator]

Every row runs the paper's scenario (two-link arm, paper noise convention, x0_hat = 0, P0 = I,
Q = 0.1 dt^2 I per step, R = 0.1 I) on the same simulated measurements, jaxobs and peer alike,
and reports ns per seed-step (wall clock; medians of ``--repeats`` timed runs after a compile
run), the peer's ns per seed-step, the ratio peer / jaxobs (above 1: jaxobs is faster) and the
largest |x_hat difference| between the two on the seeds and steps both ran (the peers compute
the same filter, so it should be round-off, or about 1e-8 for dynamax, whose solves add 1e-9 I
to the matrix they factor; "-" where not comparable). The filter peers run the
first ``--peer-steps`` samples of the same measurements (a scan's cost per step is constant),
so the whole table fits in a few minutes.

Peers (from the ``bench`` extra; a missing one is skipped with a note):
- plain ``vmap`` of the one-seed jaxobs filter (jacfwd Jacobians; ``base.run_batched``), the
  usual way to batch a JAX filter (the baseline of ``benchmarks/ekf.py`` and ``ukf.py``);
- dynamax's EKF / iterated EKF / UKF under ``jax.vmap`` over seeds;
- filterpy's ExtendedKalmanFilter with a hand-written Jacobian, a Python loop over steps, on
  ``--peer-seeds`` seeds (its cost per seed-step does not depend on the batch);
- CasADi + IPOPT solving seed 0's MHE windows one after another from the same warm starts, per
  window (``benchmarks/mhe.py``'s reference); the MHE row's ratio is per seed-step.
The design row compares the batched Theorem 1 LMI with one PSD constraint per vertex
(``benchmarks/design_lmi.py``), in seconds per design.

Every row runs after ``jaxobs.memory.keep_freed_memory()`` (jaxobs and peers in the same
process; ``--default-allocator``: without): a timed run's output then reuses the previous run's
freed buffer. Without it glibc maps each output above 32 MB afresh (jaxobs' 64 MB x_hat: 16k
page faults, a sixth of the EKF's time) while the peers' 16 MB outputs are recycled anyway.

Defaults are sized for a 2-core machine (a few minutes in all); the per-estimator scripts run
the full sizes (e.g. ``benchmarks/ekf.py``: 1000 seeds x 15000 steps).
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import jaxobs  # noqa: F401  (float64)
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.systems.two_link_arm import ArmParams, arm_drift

HERE = Path(__file__).resolve().parent


@functools.cache
def _script(name: str):
    """Import ``benchmarks/<name>.py`` as a module (the per-estimator benchmark scripts)."""
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class Row(NamedTuple):
    """One line of the table; ns figures are per seed-step, ratio = peer_ns / ns."""

    estimator: str
    seeds: int
    steps: int
    ns: float
    peer: str
    peer_seeds: int
    peer_steps: int
    peer_ns: float
    agree: float  # max |x_hat - x_hat_peer| (nan: not comparable)
    note: str = ""

    @property
    def ratio(self) -> float:
        return self.peer_ns / self.ns


def median_wall(fn: Callable, repeats: int):
    """(median wall seconds, last result) over ``repeats`` calls after a warm-up (compile):
    ``benchmarks/ekf.py``'s timer."""
    wall, _cpu, out = _script("ekf")._time(fn, repeats)
    return wall, out


def max_diff(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


# --------------------------------------------------------------------------------------------
# peers


def arm_jacobian(p: ArmParams, x: np.ndarray) -> np.ndarray:
    """d fbar / dx of the arm (no input) by hand, (4,) -> (4, 4); checked against jacfwd."""
    q1, q2, w1, w2 = x
    c, s = np.cos(q1 - q2), np.sin(q1 - q2)
    ih = 1.0 / (p.p1 * p.p3 - p.p2**2 * c**2)
    dih = -2.0 * p.p2**2 * c * s * ih**2  # d(1/h) / d(q1 - q2)
    r1 = -p.p4 * np.sin(q1) - p.p2 * s * w2**2 - p.p6 * w1
    r2 = -p.p5 * np.sin(q2) + p.p2 * s * w1**2 - p.p6 * (w2 - w1)
    dr1 = np.array([-p.p4 * np.cos(q1) - p.p2 * c * w2**2, p.p2 * c * w2**2, -p.p6,
                    -2.0 * p.p2 * s * w2])
    dr2 = np.array([p.p2 * c * w1**2, -p.p5 * np.cos(q2) - p.p2 * c * w1**2,
                    2.0 * p.p2 * s * w1 + p.p6, -p.p6])
    dd = np.array([1.0, -1.0, 0.0, 0.0])  # d(q1 - q2) / dx
    n1, n2 = p.p3 * r1 - p.p2 * c * r2, -p.p2 * c * r1 + p.p1 * r2
    J = np.zeros((4, 4))
    J[0, 2] = J[1, 3] = 1.0
    J[2] = (p.p3 * dr1 - p.p2 * c * dr2 + p.p2 * s * r2 * dd) * ih + n1 * dih * dd
    J[3] = (-p.p2 * c * dr1 + p.p1 * dr2 + p.p2 * s * r1 * dd) * ih + n2 * dih * dd
    return J


def arm_drift_numpy(p: ArmParams, x: np.ndarray) -> np.ndarray:
    """fbar(x) of the arm in numpy (the filterpy peer's model), (4,) -> (4,)."""
    q1, q2, w1, w2 = x
    c, s = np.cos(q1 - q2), np.sin(q1 - q2)
    ih = 1.0 / (p.p1 * p.p3 - p.p2**2 * c**2)
    r1 = -p.p4 * np.sin(q1) - p.p2 * s * w2**2 - p.p6 * w1
    r2 = -p.p5 * np.sin(q2) + p.p2 * s * w1**2 - p.p6 * (w2 - w1)
    return np.array([w1, w2, (p.p3 * r1 - p.p2 * c * r2) * ih, (-p.p2 * c * r1 + p.p1 * r2) * ih])


def check_hand_model(p: ArmParams = ArmParams(), count: int = 8) -> float:
    """Largest |difference| of the hand model and Jacobian from jaxobs's drift and jacfwd at
    random states; raises above 1e-12 (a wrong peer would time a different filter)."""
    x = np.random.default_rng(0).normal(scale=2.0, size=(count, 4))
    jac = jax.vmap(jax.jacfwd(lambda z: arm_drift(p, z)))(jnp.asarray(x))
    f = jax.vmap(lambda z: arm_drift(p, z))(jnp.asarray(x))
    err = max(max_diff(np.stack([arm_jacobian(p, z) for z in x]), jac),
              max_diff(np.stack([arm_drift_numpy(p, z) for z in x]), f))
    if err > 1e-12:
        raise AssertionError(f"hand-written arm model differs from jaxobs's by {err:.1e}")
    return err


def filterpy_ekf(y: np.ndarray, dt: float, Qd: np.ndarray, R: np.ndarray,
                 p: ArmParams = ArmParams()) -> np.ndarray:
    """filterpy's EKF over y (S, N+1, 2), a Python loop: update with y_k, then the Euler
    prediction x + dt f(x), P <- F P F' + Qd with F = I + dt J(x). Returns x_hat (S, N+1, 4)."""
    from filterpy.kalman import ExtendedKalmanFilter

    class ArmEKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = self.x + dt * arm_drift_numpy(p, self.x[:, 0])[:, None]

    C = np.hstack([np.eye(2), np.zeros((2, 2))])
    out = np.empty((*y.shape[:2], 4))
    for s in range(y.shape[0]):
        kf = ArmEKF(dim_x=4, dim_z=2)
        kf.x, kf.P, kf.Q, kf.R = np.zeros((4, 1)), np.eye(4), Qd, R
        for k in range(y.shape[1]):
            kf.update(y[s, k][:, None], lambda x: C, lambda x: C @ x)
            out[s, k] = kf.x[:, 0]
            kf.F = np.eye(4) + dt * arm_jacobian(p, kf.x[:, 0])
            kf.predict()
    return out


def dynamax_runner(kind: str, system, dt: float, Qd, R, iterations: int = 1):
    """jit(vmap) of dynamax's EKF (``num_iter`` = iterations) or UKF (alpha 1, beta 2, kappa 0,
    as jaxobs's defaults) on y (S, N+1, p) -> filtered means (S, N+1, n)."""
    from dynamax.nonlinear_gaussian_ssm import (
        ParamsNLGSSM,
        UKFHyperParams,
        extended_kalman_filter,
        unscented_kalman_filter,
    )

    n = system.n_states
    params = ParamsNLGSSM(
        initial_mean=jnp.zeros(n), initial_covariance=jnp.eye(n),
        dynamics_function=lambda x: x + dt * system.drift(x), dynamics_covariance=jnp.asarray(Qd),
        emission_function=system.output, emission_covariance=jnp.asarray(R))
    fields = ["filtered_means"]
    if kind == "ukf":
        hyper = UKFHyperParams(alpha=1.0, beta=2.0, kappa=0.0)

        def one(y):
            return unscented_kalman_filter(params, y, hyper, output_fields=fields).filtered_means
    else:
        def one(y):
            return extended_kalman_filter(params, y, num_iter=iterations,
                                          output_fields=fields).filtered_means
    return jax.jit(jax.vmap(one))


def _missing(module: str) -> str | None:
    return None if importlib.util.find_spec(module) is not None else (
        f"{module} not installed (pip install -e '.[bench]')")


# --------------------------------------------------------------------------------------------
# rows


def _jax_pair(args, plain, fast, tr, nb: int):
    """Time the seeds-last ``fast`` estimator on all of tr and the plain one under vmap on the
    first nb samples: (fast ns, plain ns per seed-step (wall), fast x_hat, max |difference|,
    a note with the same ratio by process CPU time: on a loaded machine the wall ratio
    mostly measures the other processes)."""
    from jaxobs.estimators import run_batched, run_seeds_last

    S, N1 = tr.y.shape[:2]
    timer = _script("ekf")._time
    t_fast, c_fast, x_fast = timer(lambda: run_seeds_last(fast, tr.y, tr.t, None).x_hat,
                                   args.repeats)
    t_p, c_p, x_p = timer(lambda: run_batched(plain, tr.y[:, :nb], tr.t[:nb], tr.u[:nb]).x_hat,
                          args.repeats)
    cf, cp = c_fast / (S * N1) * 1e9, c_p / (S * nb) * 1e9
    return (t_fast / (S * N1) * 1e9, t_p / (S * nb) * 1e9, x_fast,
            max_diff(x_fast[:, :nb], x_p), f"CPU time: {cf:,.0f} vs {cp:,.0f} ns, {cp / cf:.1f}x")


def kalman_rows(args, sc, tr, notes: list[str]) -> list[Row]:
    """EKF (seeds-last) against plain vmap, dynamax and filterpy; UKF and IEKF against plain
    vmap and dynamax. Filter statistics from ``ekf.config_for`` (the paper's Q, R, P0 = I)."""
    from jaxobs.estimators.ekf import config_for
    from jaxobs.estimators.iekf import iekf, iekf_seeds_last
    from jaxobs.estimators.ukf import ukf, ukf_seeds_last

    bench_ekf = _script("ekf")
    sysm, dt, rows = sc.system, sc.dt, []
    S, N1 = tr.y.shape[:2]
    nb = min(args.peer_steps + 1, N1)  # the peers run the first nb samples
    yb = tr.y[:, :nb]
    cfg = config_for(sc)
    Qd, R = cfg.Q * cfg.dt, cfg.R  # per-step process covariance 0.1 dt^2 I, R = 0.1 I
    which = args.only

    def dynamax_row(kind: str, label: str, ns: float, x_fast, peer: str, iterations: int = 1,
                    note: str = ""):
        why = _missing("dynamax")
        if why:
            notes.append(f"{peer} skipped: {why}")
            return
        run = dynamax_runner(kind, sysm, dt, Qd, R, iterations)
        t_d, x_d = median_wall(lambda: run(yb), args.repeats)
        rows.append(Row(label, S, N1, ns, peer, S, nb, t_d / (S * nb) * 1e9,
                        max_diff(x_fast[:, :nb], x_d), note))

    if "ekf" in which:
        plain, fast = bench_ekf._builders("ekf", sc, cfg.solver)
        ns, plain_ns, x_fast, diff, cpu = _jax_pair(args, plain, fast, tr, nb)
        label = "EKF (seeds-last)"
        rows.append(Row(label, S, N1, ns, "plain vmap(jacfwd) JAX EKF", S, nb, plain_ns, diff,
                        cpu))
        dynamax_row("ekf", label, ns, x_fast, "dynamax EKF, vmap")
        why = _missing("filterpy")
        if why:
            notes.append(f"filterpy EKF skipped: {why}")
        else:
            check_hand_model()
            ps = min(args.peer_seeds, S)
            y_np, Qd_np, R_np = np.asarray(yb[:ps]), np.asarray(Qd), np.asarray(R)
            t_f, x_f = median_wall(lambda: filterpy_ekf(y_np, dt, Qd_np, R_np), args.repeats)
            rows.append(Row(label, S, N1, ns, "filterpy EKF, hand Jacobian, Python loop", ps,
                            nb, t_f / (ps * nb) * 1e9, max_diff(x_fast[:ps, :nb], x_f)))

    if "ukf" in which:
        ns, plain_ns, x_fast, diff, cpu = _jax_pair(args, ukf(sysm, cfg),
                                                    ukf_seeds_last(sysm, cfg), tr, nb)
        label = "UKF (seeds-last)"
        rows.append(Row(label, S, N1, ns, "plain vmap JAX UKF", S, nb, plain_ns, diff, cpu))
        dynamax_row("ukf", label, ns, x_fast, "dynamax UKF, vmap")

    if "iekf" in which:
        it = args.iekf_iterations
        ns, plain_ns, x_fast, diff, cpu = _jax_pair(args, iekf(sysm, cfg, it),
                                                    iekf_seeds_last(sysm, cfg, it), tr, nb)
        label = f"IEKF, {it} it. (seeds-last)"
        rows.append(Row(label, S, N1, ns, "plain vmap JAX IEKF", S, nb, plain_ns, diff, cpu))
        dynamax_row("iekf", label, ns, x_fast, f"dynamax EKF num_iter={it}, vmap", it,
                    "another filter: dynamax conditions on y_k num_iter times")
    return rows


def nlpv_rows(args, notes: list[str]) -> list[Row]:
    """The NLPV observer (seeds-last; the paper's printed gains on its shared-noise scenario,
    as ``benchmarks/ekf.py``) against the plain vmap of the one-seed observer."""
    sc = paper_scenario(t_final=round(args.steps * 1e-3, 10), noise_maps="shared")
    tr = simulate(sc, args.seeds)
    S, N1 = tr.y.shape[:2]
    nb = min(args.peer_steps + 1, N1)
    plain, fast = _script("ekf")._builders("nlpv", sc, "tsit5")
    ns, plain_ns, _, diff, cpu = _jax_pair(args, plain, fast, tr, nb)
    return [Row("NLPV observer (seeds-last)", S, N1, ns, "plain vmap JAX NLPV observer", S, nb,
                plain_ns, diff, f"paper's gains, shared noise; {cpu}")]


def mhe_rows(args, notes: list[str]) -> list[Row]:
    """The batched MHE (paper's weights, dt = 0.05) against CasADi + IPOPT on seed 0's windows."""
    from jaxobs.estimators import mhe

    bench_mhe = _script("mhe")
    mhe_dt = 0.05
    steps = args.mhe_steps
    sc = paper_scenario(t_final=round(steps * mhe_dt, 10))
    tr = simulate(sc, args.mhe_seeds)
    cfg = mhe.MHEConfig(mhe_dt=mhe_dt)
    t_run, res = median_wall(lambda: mhe.run_mhe_batched(cfg, sc.system, tr.y, tr.t, tr.u),
                             args.repeats)
    S, M1 = res.x_hat.shape[:2]
    ns = t_run / (S * M1) * 1e9
    conv = mhe.convergence_statistics(res.diagnostics)["converged_share"]
    label = f"MHE, N={cfg.horizon}, dt={mhe_dt:g} (batched)"
    why = _missing("casadi")
    if why:
        notes.append(f"CasADi + IPOPT MHE skipped: {why}")
        return [Row(label, S, M1, ns, "-", 0, 0, float("nan"), float("nan"),
                    f"converged {conv:.3f}")]
    ref = bench_mhe.Reference(cfg, sc.system, tr, None)
    ref.round()  # warm-up
    rounds = [ref.round() for _ in range(args.repeats)]
    per_window = float(np.median([r[0] for r in rounds]))
    rel, ok = rounds[-1][1], rounds[-1][2]
    return [Row(label, S, M1, ns, "CasADi + IPOPT, seed 0, window by window", 1, ref.M,
                per_window * 1e9, float("nan"),
                f"converged {conv:.3f}; max rel cost diff {rel.max():.1e}; "
                f"IPOPT success {ok.mean():.2f}")]


def design_rows(args, notes: list[str]) -> list[Row]:
    """Theorem 1 on the arm (16 vertices): batched LMI vs one PSD constraint per vertex."""
    from jaxobs.design.defaults import arm_design_inputs
    from jaxobs.design.nlpv_lmi import design_nlpv
    from jaxobs.design.polytope import box_from_bounds, vertices

    bench_lmi = _script("design_lmi")
    inp = arm_design_inputs()
    emb, sigma = inp.embedding, 0.01
    C, E, D = (np.asarray(a) for a in (emb.system.C, emb.system.E, emb.system.D))
    t_ours, _ = median_wall(lambda: design_nlpv(emb, inp.theta_bounds, inp.gamma, sigma=sigma,
                                                check=False).mu, args.repeats)
    verts = vertices(box_from_bounds(inp.theta_bounds, emb.theta_names))
    W = np.hstack([np.ones((len(verts), 1)), verts[:, list(emb.gain_parameters)]])
    F, G = emb.A.evaluate_numpy(verts), emb.G.evaluate_numpy(verts)
    t_base, _ = median_wall(
        lambda: bench_lmi.per_vertex(F, W, C, E, D, sigma, G, inp.gamma)[0], args.repeats)
    return [Row("design: Theorem 1 LMI, 16 vertices (s)", 1, 1, t_ours * 1e9,
                "cvxpy, one PSD constraint per vertex", 1, 1, t_base * 1e9, float("nan"),
                "figures are seconds per design")]


# --------------------------------------------------------------------------------------------


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        cpu = platform.processor() or cpu
    return (f"{os.cpu_count()} cpus ({cpu}), jax {jax.__version__} "
            f"({jax.default_backend()}), Python {platform.python_version()}")


def _fmt_ns(v: float) -> str:
    if not np.isfinite(v):
        return "-"
    return f"{v / 1e9:.3f} s" if v >= 1e8 else f"{v:,.0f}"


def table(rows: list[Row]) -> str:
    """The rows as a markdown table."""
    head = ("| estimator | seeds | steps | ns / seed-step | peer | peer seeds x steps | "
            "peer ns / seed-step | ratio | max abs x_hat diff | note |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        agree = "-" if not np.isfinite(r.agree) else f"{r.agree:.1e}"
        ratio = "-" if not np.isfinite(r.peer_ns) else f"{r.ratio:.1f}x"
        lines.append(f"| {r.estimator} | {r.seeds} | {r.steps} | {_fmt_ns(r.ns)} | {r.peer} | "
                     f"{r.peer_seeds} x {r.peer_steps} | {_fmt_ns(r.peer_ns)} | {ratio} | "
                     f"{agree} | {r.note} |")
    return "\n".join(lines)


ALL = ("ekf", "ukf", "iekf", "nlpv", "mhe", "design")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=2000, help="filter steps (dt = 0.001)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--peer-steps", type=int, default=500,
                    help="steps the filter peers run (the first ones; cost per step is constant)")
    ap.add_argument("--peer-seeds", type=int, default=10, help="seeds of the Python-loop peer")
    ap.add_argument("--mhe-seeds", type=int, default=100)
    ap.add_argument("--mhe-steps", type=int, default=100, help="MHE steps at dt = 0.05")
    ap.add_argument("--iekf-iterations", type=int, default=2)
    ap.add_argument("--only", default=",".join(ALL), help=f"comma-separated subset of {ALL}")
    ap.add_argument("--default-allocator", action="store_true",
                    help="leave the C allocator as it is (default: jaxobs.memory."
                         "keep_freed_memory, for every row and peer)")
    args = ap.parse_args(argv)
    args.only = tuple(w.strip() for w in args.only.split(",") if w.strip())
    bad = [w for w in args.only if w not in ALL]
    if bad:
        ap.error(f"--only: unknown {', '.join(bad)}; expected a subset of {', '.join(ALL)}")
    allocator = _script("ekf").set_allocator(args.default_allocator)  # before JAX's threads
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {machine()}; load average {load:.2f}; {allocator}")
    print(f"sizes: {args.seeds} seeds x {args.steps + 1} steps (filters, paper scenario, "
          f"dt = 0.001; peers on the first {args.peer_steps + 1} steps, the Python loop on "
          f"{args.peer_seeds} seeds), MHE {args.mhe_seeds} seeds x {args.mhe_steps + 1} steps "
          f"at dt = 0.05; medians of {args.repeats} runs after a compile run", flush=True)
    t0 = time.perf_counter()
    notes: list[str] = []
    rows: list[Row] = []
    if {"ekf", "ukf", "iekf"} & set(args.only):
        sc = paper_scenario(t_final=round(args.steps * 1e-3, 10))
        rows += kalman_rows(args, sc, simulate(sc, args.seeds), notes)
    if "nlpv" in args.only:
        rows += nlpv_rows(args, notes)
    if "mhe" in args.only:
        rows += mhe_rows(args, notes)
    if "design" in args.only:
        rows += design_rows(args, notes)
    print()
    print(table(rows))
    for note in notes:
        print(f"note: {note}")
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
