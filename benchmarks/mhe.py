"""MHE: per seed-step time against CasADi + IPOPT on the same windows, solvers, and errors.

    python benchmarks/mhe.py            # the full run (a few minutes on 2 CPU cores)
    python benchmarks/mhe.py --quick    # fewer seeds, shorter runs (a smoke test)
    python benchmarks/mhe.py --fine     # only the dt = 0.001 rows (100 seeds, 15 s), timed

Prints, all measured in this run (medians of repeats where a run is short):
1. jaxobs MHE (default config: the paper's weights, Euler, the optax Gauss-Newton chain) per
   seed-step for 1000 seeds at dt = 0.05 and 100 seeds at dt = 0.001 over 15 s (wall time,
   compile apart), and the noise-model weights at dt = 0.001 (the study's finest row), target
   45 s;
2. the reference: CasADi + IPOPT (or, without casadi, scipy least_squares, labelled) solving
   the same windows of seed 0 one after another from the same warm starts, per window, and
   the largest relative cost difference between the two optima; the ratio and the 20x floor;
3. the window solvers (``jaxobs.estimators.mhe_optax``): the Gauss-Newton chain, L-BFGS
   preconditioned by the block-tridiagonal Hessian and plain L-BFGS, iterations and time to the
   same optimum, on the paper's and the noise-model weights;
4. L2 errors (5..15 s and 0..15 s, medians over seeds) at MHE dt = 0.1, 0.05, 0.001 on the
   EKF's truth (dt = 0.001, every k-th measurement) for the paper's weights and for the
   noise-model weights, the paper's own way (truth re-simulated at the MHE dt) beside them,
   and the paper's rows.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxobs  # noqa: F401  (float64)
from jaxobs.estimators import mhe
from jaxobs.metrics import error_summary
from jaxobs.simulate import paper_scenario, simulate
from jaxobs.systems.two_link_arm import ArmParams

PAPER_ROWS = {  # Table 2: 0..15 s then 5..15 s
    0.1: ([0.2101, 0.2267, 0.3338, 0.4401], [0.1413, 0.1327, 0.0972, 0.1091]),
    0.05: ([0.2046, 0.2426, 0.2679, 0.2427], [0.0812, 0.0759, 0.0941, 0.1012]),
}


def timed(fn, repeats: int = 1):
    """(result, median wall seconds) over ``repeats`` calls after one warm-up call."""
    out = jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def aot_run(cfg, system, tr):
    """Compile (timed) then run (timed) the batched MHE once: (result, compile s, run s,
    run CPU s of this process: what the run costs whatever the machine's load)."""
    idx = mhe.mhe_sample_indices(tr.t, cfg.mhe_dt)
    y = jnp.asarray(tr.y)[:, idx]
    u = jnp.asarray(tr.u)[idx]
    x0 = jnp.zeros((y.shape[0], system.n_states))
    t0 = time.perf_counter()
    compiled = mhe._run_core.lower(cfg, mhe._ByIdentity(system), y, u, x0).compile()
    t1, c1 = time.perf_counter(), time.process_time()
    res = jax.block_until_ready(compiled(cfg, y, u, x0))
    t2, c2 = time.perf_counter(), time.process_time()
    return res, t1 - t0, t2 - t1, c2 - c1


def window_sequence(cfg, system, tr, seed: int = 0, n_windows: int | None = None):
    """The windows seed ``seed`` meets in a run: (WindowData (M, ...), warm starts, our costs)."""
    idx = mhe.mhe_sample_indices(tr.t, cfg.mhe_dt)
    if n_windows is not None:
        idx = idx[:n_windows]
    y = jnp.asarray(tr.y)[seed, idx]
    u = jnp.asarray(tr.u)[idx]

    @jax.jit
    def scan(y, u):
        def body(st, inp):
            window, z0, _ = mhe.next_window(cfg, system, st, *inp)
            st, _, info = mhe.mhe_step(cfg, system, st, *inp)
            return st, (window, z0, info.cost)

        return jax.lax.scan(body, mhe.mhe_init(cfg, system, jnp.zeros(system.n_states)),
                            (y, u))[1]

    return jax.tree.map(np.asarray, scan(y, u))


def casadi_solver(cfg, K: int, n: int = 4, p: int = 2, s: int = 2):
    """IPOPT on the window problem with the window's states as variables (K n of them)."""
    import casadi as ca

    pr = ArmParams()
    dt = cfg.mhe_dt

    def f(x, u):
        q1, q2, dq1, dq2 = x[0], x[1], x[2], x[3]
        sn, c = ca.sin(q1 - q2), ca.cos(q1 - q2)
        h = pr.p1 * pr.p3 - pr.p2**2 * c**2
        g1 = -pr.p4 * ca.sin(q1) - (pr.p2 * sn * dq2**2 + pr.p6 * dq1) + pr.p7 * u[0]
        g2 = -pr.p5 * ca.sin(q2) - (-pr.p2 * sn * dq1**2 + pr.p6 * (dq2 - dq1)) + pr.p7 * u[1]
        return ca.vertcat(dq1, dq2, (pr.p3 * g1 - pr.p2 * c * g2) / h,
                          (-pr.p2 * c * g1 + pr.p1 * g2) / h)

    def F(x, u):
        if cfg.discretisation == "euler":
            return x + dt * f(x, u)
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    Z = ca.SX.sym("z", K * n)
    xb, P, Ww, Wv = ca.SX.sym("xb", n), ca.SX.sym("P", n, n), ca.SX.sym("Ww", n, n), \
        ca.SX.sym("Wv", p, p)
    Y, U, M = ca.SX.sym("y", p, K), ca.SX.sym("u", s, K), ca.SX.sym("m", K)
    z = [Z[i * n:(i + 1) * n] for i in range(K)]
    r0 = z[0] - xb
    J = ca.mtimes([r0.T, P, r0])
    for i in range(K - 1):
        w = z[i + 1] - F(z[i], U[:, i])
        J += ca.mtimes([w.T, Ww, w])
    for i in range(K):
        v = Y[:, i] - z[i][:2]
        J += M[i] * ca.mtimes([v.T, Wv, v])
    par = ca.vertcat(xb, ca.vec(P), ca.vec(Ww), ca.vec(Wv), ca.vec(Y), ca.vec(U), M)
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-10,
            "ipopt.sb": "yes"}
    solver = ca.nlpsol("mhe", "ipopt", {"x": Z, "f": J, "p": par}, opts)

    def solve(window, z0):
        pv = np.concatenate([window.x_bar, window.prior_weight.T.ravel(),
                             window.process_weight.T.ravel(),
                             window.measurement_weight.T.ravel(), window.y.ravel(),
                             window.u.ravel(), window.mask])
        sol = solver(x0=z0.ravel(), p=pv)
        return float(sol["f"]), solver.stats()["success"]

    return solve, f


def scipy_solver(cfg, K: int, system):
    """scipy least_squares (TRF, JAX Jacobian) on the same residual form: the fallback."""
    from scipy.optimize import least_squares

    F = mhe.discretise(system, cfg.mhe_dt, cfg.discretisation)

    @jax.jit
    def res(zf, window, chol):
        z = zf.reshape(K, -1)
        L0, Lw, Lv = chol
        rw = (z[1:] - jax.vmap(F)(z[:-1], window.u[:-1])) @ Lw
        rv = (window.y - z @ system.C.T) @ Lv * jnp.sqrt(window.mask)[:, None]
        return jnp.concatenate([L0.T @ (z[0] - window.x_bar), rw.ravel(), rv.ravel()])

    jac = jax.jit(jax.jacfwd(res))

    def solve(window, z0):
        chol = [np.linalg.cholesky(w) for w in (window.prior_weight, window.process_weight,
                                                window.measurement_weight)]
        sol = least_squares(lambda v: np.asarray(res(v, window, chol)), z0.ravel(),
                            jac=lambda v: np.asarray(jac(v, window, chol)), method="trf",
                            ftol=1e-12, xtol=1e-12, gtol=1e-12)
        return 2.0 * float(sol.cost), bool(sol.success)

    return solve


class Reference:
    """The reference solver on seed 0's windows (the same warm starts as jaxobs)."""

    def __init__(self, cfg, system, tr, n_windows: int | None):
        self.wins, self.z0s, self.ours = window_sequence(cfg, system, tr, 0, n_windows)
        self.M, K = self.z0s.shape[0], self.z0s.shape[1]
        try:
            self.solve, f_ca = casadi_solver(cfg, K)
            self.label = "CasADi + IPOPT (exact Hessian, tol 1e-10)"
            x = np.random.default_rng(0).normal(size=(5, 4))
            f_jax = jax.vmap(lambda xx: system.vector_field(xx, jnp.zeros(2)))(x)
            f_c = np.array([np.asarray(f_ca(xx, np.zeros(2))).ravel() for xx in x])
            assert np.allclose(f_c, f_jax, rtol=1e-12, atol=1e-12), "CasADi model != jaxobs"
        except ImportError:
            self.solve = scipy_solver(cfg, K, system)
            self.label = "scipy least_squares TRF (casadi not installed)"
        self.windows = [jax.tree.map(lambda a, k=k: a[k], self.wins) for k in range(self.M)]

    def round(self):
        """Solve every window once: (seconds per window, rel cost diff (M,), success (M,))."""
        costs, ok = np.empty(self.M), np.empty(self.M, bool)
        t0 = time.perf_counter()
        for k in range(self.M):
            costs[k], ok[k] = self.solve(self.windows[k], self.z0s[k])
        per = (time.perf_counter() - t0) / self.M
        return per, np.abs(self.ours - costs) / np.maximum(np.abs(costs), 1e-300), ok


def errors(tr, res, cfg):
    idx = mhe.mhe_sample_indices(tr.t, cfg.mhe_dt)
    summ = error_summary(np.asarray(tr.t)[idx], np.asarray(tr.x)[:, idx],
                         np.asarray(res.x_hat))
    return (np.asarray(summ["windows"]["0-15"]["median"]),
            np.asarray(summ["windows"]["5-15"]["median"]), summ["diverged"])


def fmt(v):
    return " ".join(f"{x:.4f}" for x in v)


def fine_rows(seeds: int = 100, t_final: float = 15.0) -> int:
    """The dt = 0.001 rows alone: the paper's weights and the noise-model weights, 100 seeds
    over 15 s, compile and run timed apart, with the run's process CPU time and the load."""
    sc = paper_scenario(t_final=t_final)
    tr = simulate(sc, seeds)
    for name, cfg in (("paper weights", mhe.MHEConfig(mhe_dt=0.001)),
                      ("noise-model weights", mhe.noise_model_config(sc, 0.001))):
        load = os.getloadavg()[0]
        res, comp, run, cpu = aot_run(cfg, sc.system, tr)
        st = mhe.convergence_statistics(res.diagnostics)
        print(f"dt = 0.001, {name}: {seeds} seeds x {res.x_hat.shape[1]} steps: {comp:.1f} s "
              f"compile + {run:.1f} s run = {comp + run:.1f} s [target < 45 s: "
              f"{'PASS' if comp + run < 45 else 'FAIL'}]; run CPU {cpu:.1f} s; load "
              f"{load:.1f} -> {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; converged "
              f"{st['converged_share']:.4f}, iterations mean {st['iterations_mean']:.2f}",
              flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer seeds and windows")
    ap.add_argument("--fine", action="store_true",
                    help="only the dt = 0.001 rows (compile + run wall, run CPU time, load)")
    args = ap.parse_args(argv)
    if args.fine:
        return fine_rows()
    quick = args.quick
    s_coarse, s_fine = (100, 10) if quick else (1000, 100)
    t_fine = 3.0 if quick else 15.0
    sc = paper_scenario()
    system = sc.system
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, "
          f"{jax.local_device_count()} device(s); paper scenario dt = 0.001, T = 15 s")

    # ---- 1./2. timings of the default config, interleaved with the reference on seed 0's
    # windows (this machine's load varies by 2x within minutes: alternate, take medians)
    cfg05 = mhe.MHEConfig(mhe_dt=0.05)
    tr = simulate(sc, s_coarse)
    ref05 = Reference(cfg05, system, tr, None)
    ref05.round()  # warm-up
    ours05, refs05 = [], []
    res05 = jax.block_until_ready(mhe.run_mhe_batched(cfg05, system, tr.y, tr.t, tr.u))
    for _ in range(3):
        refs05.append(ref05.round())
        t0 = time.perf_counter()
        res05 = jax.block_until_ready(mhe.run_mhe_batched(cfg05, system, tr.y, tr.t, tr.u))
        ours05.append(time.perf_counter() - t0)
    M05 = res05.x_hat.shape[1]
    t05 = float(np.median(ours05))
    per05 = t05 / (s_coarse * M05)
    st05 = mhe.convergence_statistics(res05.diagnostics)
    print(f"\n[1] jaxobs MHE, default config ({cfg05.discretisation}, {cfg05.solver}, "
          f"N = {cfg05.horizon}, tol {cfg05.tol:g}, {mhe.SEED_CHUNK} seeds per vmapped chunk):")
    print(f"  dt = 0.05 : {s_coarse} seeds x {M05} steps in {t05:.2f} s (median of 3: "
          f"{' '.join(f'{v:.1f}' for v in ours05)}) -> {per05 * 1e6:.1f} us per seed-step; "
          f"converged {st05['converged_share']:.4f}, iterations mean "
          f"{st05['iterations_mean']:.2f} max {st05['iterations_max']}")
    sc_f = paper_scenario(t_final=t_fine)
    tr_f = simulate(sc_f, s_fine)
    cfg001 = mhe.MHEConfig(mhe_dt=0.001)
    ref001 = Reference(cfg001, system, tr_f, 300 if quick else 1500)
    ref001.round()  # warm-up
    refs001 = [ref001.round()]
    res001, c001, r001, cpu001 = aot_run(cfg001, system, tr_f)
    refs001.append(ref001.round())
    M001 = res001.x_hat.shape[1]
    per001 = r001 / (s_fine * M001)
    st001 = mhe.convergence_statistics(res001.diagnostics)
    verdict = "PASS" if c001 + r001 < 45 and t_fine == 15.0 else (
        "FAIL" if t_fine == 15.0 else "n/a (quick)")
    print(f"  dt = 0.001: {s_fine} seeds x {M001} steps ({t_fine:g} s) in {r001:.1f} s run + "
          f"{c001:.1f} s compile = {r001 + c001:.1f} s [target < 45 s: {verdict}] (run CPU "
          f"time {cpu001:.1f} s; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} "
          f"cores) -> "
          f"{per001 * 1e6:.1f} us per seed-step; converged {st001['converged_share']:.4f}, "
          f"iterations mean {st001['iterations_mean']:.2f} max {st001['iterations_max']}")

    cfg_nm = mhe.noise_model_config(sc_f, 0.001)
    res_nm, c_nm, r_nm, _ = aot_run(cfg_nm, system, tr_f)
    st_nm = mhe.convergence_statistics(res_nm.diagnostics)
    print(f"  dt = 0.001, noise-model weights (the study's row): {r_nm:.1f} s run + {c_nm:.1f} s "
          f"compile = {r_nm + c_nm:.1f} s [target < 45 s: "
          f"{'PASS' if r_nm + c_nm < 45 else 'FAIL'}{'' if t_fine == 15.0 else ', quick'}]; "
          f"converged {st_nm['converged_share']:.4f}, iterations median "
          f"{st_nm['iterations_median']:.0f} max {st_nm['iterations_max']}")

    print("\n[2] reference, seed 0's windows one at a time from the same warm starts, timed "
          "in rounds between the jaxobs runs above:")
    for ref, rounds, per, name in ((ref05, refs05, per05, "dt = 0.05 "),
                                   (ref001, refs001, per001, "dt = 0.001")):
        ref_per = float(np.median([r[0] for r in rounds]))
        rel = np.max([r[1] for r in rounds], axis=0)
        ok = np.all([r[2] for r in rounds], axis=0)
        ratio = ref_per / per
        print(f"  {name}: {ref.label}: {ref.M} windows, {ref_per * 1e3:.3f} ms per window "
              f"(rounds: {' '.join(f'{r[0] * 1e3:.2f}' for r in rounds)}; success "
              f"{ok.mean():.3f}); max rel cost diff to jaxobs {rel.max():.2e} "
              f"(median {np.median(rel):.1e})")
        print(f"             ratio reference / jaxobs per seed-step = {ratio:.1f}x "
              f"[floor 20x: {'PASS' if ratio >= 20 and rel.max() < 1e-6 else 'FAIL'}]")

    # ---- 3. Gauss-Newton vs L-BFGS (same windows, same batch)
    s_cmp = 20 if quick else 100
    sub = jax.tree.map(lambda a: a[:s_cmp] if a.ndim and a.shape[0] == s_coarse else a, tr)
    out = {}
    print(f"\n[3] solvers to the same optimum (tol {cfg05.tol:g} on |grad V|_inf / max(1, V)), "
          f"{s_cmp} seeds, dt = 0.05:")
    for weights, solvers in (("paper", ("gauss-newton", "lbfgs", "lbfgs-plain")),
                             ("noise-model", ("gauss-newton", "lbfgs"))):
        for solver in solvers:
            cfg = (mhe.MHEConfig(mhe_dt=0.05, solver=solver) if weights == "paper"
                   else mhe.noise_model_config(sc, 0.05, solver=solver))
            r, tt = timed(lambda cfg=cfg: mhe.run_mhe_batched(cfg, system, sub.y, sub.t, sub.u),
                          1)
            st = mhe.convergence_statistics(r.diagnostics)
            if weights == "paper":
                out[solver] = r
            print(f"  {weights:11s} {solver:12s}: {tt / (s_cmp * M05) * 1e6:8.1f} us per "
                  f"seed-step, iterations mean {st['iterations_mean']:.1f} median "
                  f"{st['iterations_median']:.0f} max {st['iterations_max']}, converged "
                  f"{st['converged_share']:.4f}")
    dx = np.max(np.abs(np.asarray(out["gauss-newton"].x_hat - out["lbfgs"].x_hat)))
    dc = np.max(np.abs(np.asarray(out["gauss-newton"].diagnostics.cost)
                       - np.asarray(out["lbfgs"].diagnostics.cost))
                / np.asarray(out["gauss-newton"].diagnostics.cost))
    print(f"  paper weights, gauss-newton vs lbfgs: max |x_hat difference| {dx:.1e}, max rel "
          f"cost difference {dc:.1e}")

    # ---- 4. errors
    s_err = 20 if quick else 100
    tr_e = jax.tree.map(lambda a: a[:s_err] if a.ndim and a.shape[0] == s_coarse else a, tr)
    print(f"\n[4] L2 errors, median over {s_err} seeds (fine grid: {s_fine} seeds, "
          f"{t_fine:g} s), states q1 q2 dq1 dq2:")
    print(f"  {'setting':52s} {'0..15 s':29s}   {'5..15 s':29s}")

    def row(label, e):
        e0, e5, div = e
        print(f"  {label:52s} {fmt(e0)}   {fmt(e5)}" + (f"  ({div} diverged)" if div else ""))

    for dt in (0.1, 0.05):
        row(f"paper's Table 2, dt = {dt}", (np.array(PAPER_ROWS[dt][0]),
                                            np.array(PAPER_ROWS[dt][1]), 0))
    for name, make in (("paper weights (Ww 200, Wv 1, W0 100, l0 1)",
                        lambda dt, scn: mhe.MHEConfig(mhe_dt=dt)),
                       ("noise-model weights + EKF arrival",
                        lambda dt, scn: mhe.noise_model_config(scn, dt))):
        for dt in (0.1, 0.05):
            cfg = make(dt, sc)
            row(f"{name}, dt = {dt}",
                errors(tr_e, mhe.run_mhe_batched(cfg, system, tr_e.y, tr_e.t, tr_e.u), cfg))
        cfg = make(0.001, sc_f)
        r = res001 if name.startswith("paper") else \
            mhe.run_mhe_batched(cfg, system, tr_f.y, tr_f.t, tr_f.u)
        if t_fine == 15.0:
            row(f"{name}, dt = 0.001", errors(tr_f, r, cfg))
    for dt in (0.1, 0.05):  # the paper's own way: the truth re-simulated at the MHE dt
        sc_p = paper_scenario(dt=dt)
        tr_p = simulate(sc_p, s_err)
        for name, cfg in (("paper weights", mhe.MHEConfig(mhe_dt=dt)),
                          ("noise-model weights", mhe.noise_model_config(sc_p, dt))):
            row(f"paper's way (truth at dt = {dt}), {name}",
                errors(tr_p, mhe.run_mhe_batched(cfg, system, tr_p.y, tr_p.t, tr_p.u), cfg))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
