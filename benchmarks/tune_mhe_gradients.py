"""MHE weight gradients: implicit differentiation at the optimum against unrolled Gauss-Newton.

    python benchmarks/tune_mhe_gradients.py            # 4 training seeds, 15 s, MHE dt 0.05
    python benchmarks/tune_mhe_gradients.py --quick    # 1 seed, 3 s, loss window 1..3 s

For the tuning loss of ``jaxobs.study.tuning`` (mean over seeds of the summed per-state L2 error)
at the paper's weights and at a tuned-like point, prints per gradient method the seconds per
gradient (median of 3 after compiling) and the largest error against central finite differences
(step 1e-4 in the log-weights) of the *converged* MHE's loss (tol 1e-11), relative to the
largest FD component:
- implicit: ``jax.grad`` through ``run_mhe_batched`` (the IFT derivative at each window's
  optimum), at the tuning default (tol 1e-6, at most 20 iterations) and at tol 1e-11;
- unrolled k: exactly k undamped Gauss-Newton steps per window from the usual warm start,
  differentiated by unrolling (the warm starts carry derivatives too); k = 1, 2, 3, 5.
The FD reference itself is the baseline of the same run.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxobs  # noqa: F401  (float64)
from jaxobs.estimators._mhe_solvers import Model, block_tridiag_solve, linearize
from jaxobs.estimators.mhe import MHEConfig, MHEState, discretise, mhe_init, next_window
from jaxobs.simulate import paper_scenario
from jaxobs.study.tuning import (
    KEYS,
    l2_on_window,
    log_weights_of,
    loss_and_grad,
    mhe_data,
    with_log_weights,
)


def unrolled_run(config: MHEConfig, system, data, iterations: int):
    """x_hat (S, M+1, n) with exactly ``iterations`` Gauss-Newton steps per window."""
    model = Model(discretise(system, config.mhe_dt, config.discretisation),
                  np.asarray(system.C))

    def one(y):
        def body(st: MHEState, inp):
            window, z0, (x_a, P) = next_window(config, system, st, *inp)

            def gauss_newton(z, _):
                lin = linearize(model, z, window)
                return z + block_tridiag_solve(lin.diag, lin.off, -lin.grad), None

            z, _ = jax.lax.scan(gauss_newton, z0, None, length=iterations)
            x_hat = z[jnp.minimum(st.count, config.horizon)]
            return MHEState(z, window, st.count + 1, st.x_bar0, x_a, P, st.nodes), x_hat

        st0 = mhe_init(config, system, jnp.zeros(system.n_states))
        return jax.lax.scan(body, st0, (y, data.u))[1]

    return jax.vmap(one)(data.y)


def timed(fn, *args, repeats: int = 3):
    """(output, median seconds) of a compiled fn over ``repeats`` calls after one warm-up."""
    compiled = jax.jit(fn).lower(*args).compile()
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times))


def flat(d):
    return jnp.concatenate([jnp.ravel(d[k]) for k in KEYS])


SIZES = {"arrival": 4, "process": 4, "measurement": 2}  # the arm: n = 4 states, p = 2 outputs


def unflat(v):
    out, i = {}, 0
    for k in KEYS:
        out[k] = v[i:i + SIZES[k]]
        i += SIZES[k]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    t_final, window, seeds = (3.0, (1.0, 3.0), [0]) if args.quick else (15.0, (5.0, 15.0),
                                                                        [0, 1, 2, 3])
    sc = paper_scenario(t_final=t_final)
    system = sc.system
    data = mhe_data(sc, seeds, 0.05, window)
    base = MHEConfig(mhe_dt=0.05)
    paper = log_weights_of(base, 4, 2)
    tuned_like = {"arrival": np.log([500.0, 3000, 400, 7e4]),
                  "process": np.log([800.0, 1e4, 3e5, 4e4]), "measurement": np.log([1.5, 13])}
    tight = MHEConfig(mhe_dt=0.05, tol=1e-11, max_iters=50)
    print(f"seeds {seeds}, t_final {t_final:g} s, loss window {window}, MHE dt 0.05, horizon 10")
    for name, point in (("paper weights", paper), ("tuned-like weights", tuned_like)):
        v0 = flat(point)

        def converged_loss(v, cfg=tight):
            return loss_and_grad(unflat(v), cfg, system, data)[0][0]

        eps = 1e-4
        t0 = time.perf_counter()
        fd = np.array([(converged_loss(v0.at[i].add(eps)) - converged_loss(v0.at[i].add(-eps)))
                       / (2 * eps) for i in range(v0.size)])
        t_fd = time.perf_counter() - t0
        scale = np.max(np.abs(fd))
        print(f"\n{name}: loss {float(converged_loss(v0)):.6f}; central FD (20 converged runs, "
              f"{t_fd:.1f} s incl. compile) max |dL/dlogw| = {scale:.3g}")
        print(f"  {'method':<22} {'s/grad':>8} {'max err/max|FD|':>16}")
        for cfg in (base, tight):  # the tuning default (tol 1e-6, max 20 iterations), tight
            _, sec = timed(lambda p, cfg=cfg: loss_and_grad(p, cfg, system, data), point)
            g = flat(loss_and_grad(point, cfg, system, data)[1])
            print(f"  {f'implicit tol {cfg.tol:g}':<22} {sec:8.3f} "
                  f"{np.max(np.abs(np.asarray(g) - fd)) / scale:16.2e}")
        for k in (1, 2, 3, 5):
            def loss_k(v, k=k):
                cfg = with_log_weights(base, unflat(v))
                x_hat = unrolled_run(cfg, system, data, k)
                return jnp.mean(jnp.sum(l2_on_window(data.x, x_hat, data.quad), axis=-1))

            (_, g), sec = timed(jax.value_and_grad(loss_k), v0)
            print(f"  {f'unrolled {k} GN steps':<22} {sec:8.3f} "
                  f"{np.max(np.abs(np.asarray(g) - fd)) / scale:16.2e}")


if __name__ == "__main__":
    main()
