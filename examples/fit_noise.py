"""Learn noise covariances (and a physical parameter) by maximum likelihood through the EKF.

    python examples/fit_noise.py [--quick] [--plot loss.png]

1. A pendulum (dynamax's demo: Euler, dt = 0.0125, g = 9.8) with its angle measured
   (y = x1 + v, v ~ N(0, 1e-3)) and process noise on both states, Q = diag(1e-4, 0.1) per
   step: 50 simulated trajectories of 400 steps from x0 ~ N((pi/2, 0), 0.1 I); Q (a full 2x2
   covariance, log-Cholesky) and R fitted from Q = 4 Q_true, R = R_true / 4 by ``jaxobs.fit``
   (L-BFGS, ``lbfgs``) on the sum of the EKF's log-likelihoods (``ekf.log_likelihood``,
   vmapped over the trajectories). Errors: |Q - Q_true|_F / |Q_true|_F, each diagonal entry, R.
2. The two-link arm (paper noise convention: x_{k+1} = x_k + dt (f + w_k), y_k = C x_k + v_k)
   with w ~ N(0, I4), v ~ N(0, 1e-4 I2) (chosen so that the process noise shows above the
   measurement noise; the paper's 0.1 and 0.1 were not tried here): 50 trajectories of 3 s
   sampled at dt = 5 ms (600 steps) from x0 = (1, 1, 1, 1) under a sinusoidal torque; the
   EKF's Q = q dt I4 (intensity), R = r I2 and the friction p6 (an array leaf of
   ``two_link_arm``) fitted from q, r and p6 off by factors 3, 1/3 and 1.5. (1 s at 1 ms, the
   earlier setting, costs 1000 steps and gave p6 to 3.4%; 1 s at 2 ms gave 1.5%, 8.7% and
   1.3% on seeds 0-49, 50-99, 100-149: too little of the friction shows in 1 s. 3 s at 5 ms:
   0.5%, 0.8%, 3.2%.)

Speed: both fits take their gradients by forward mode (``fit(..., gradient="forward")``: 3-4
parameters through a long scan) and L-BFGS with a backtracking line search on the value alone
(``lbfgs``); each fit compiles once.

Each fit prints its progress, the truth, the estimate and the relative errors; the loss curves
(-log-likelihood per sample) are plotted to --plot. --quick: the pendulum only, 8 short
trajectories, 5 Adam iterations (the test suite's run: Adam compiles no line search; the
accuracy targets are for the full run).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxobs  # noqa: F401  (float64)
from jaxobs.estimators import ekf as E
from jaxobs.fit import fit
from jaxobs.simulate import Scenario, simulate
from jaxobs.systems.model import StateSpaceModel
from jaxobs.systems.two_link_arm import ArmParams, two_link_arm

DT, G = 0.0125, 9.8


def pendulum(x, u):
    return jnp.array([x[0] + x[1] * DT, x[1] - G * jnp.sin(x[0]) * DT])


PENDULUM = StateSpaceModel(pendulum, n_states=2, C=[[1.0, 0.0]], time="discrete",
                           name="pendulum")


def pendulum_data(n_traj: int, steps: int, Q, R, seed: int = 0):
    """(y (S, N+1, 1), t (N+1,)) from the pendulum with x0 ~ N((pi/2, 0), 0.1 I)."""
    def one(key):
        k0, kw, kv = jax.random.split(key, 3)
        x0 = jnp.array([np.pi / 2, 0.0]) + jnp.sqrt(0.1) * jax.random.normal(k0, (2,))
        w = jax.random.multivariate_normal(kw, jnp.zeros(2), Q, (steps,))
        v = jnp.sqrt(R[0, 0]) * jax.random.normal(kv, (steps + 1, 1))

        def step(x, wk):
            return pendulum(x, None) + wk, x

        xN, xs = jax.lax.scan(step, x0, w)
        xs = jnp.concatenate([xs, xN[None]])
        return xs[:, :1] + v

    keys = jax.random.split(jax.random.PRNGKey(seed), n_traj)
    return jax.jit(jax.vmap(one))(keys), DT * np.arange(steps + 1)


def lbfgs():
    """L-BFGS with a backtracking (Armijo) line search on the loss value alone: the step
    compiles the loss's value and gradient once plus its value (optax's default zoom line
    search compiles the value and gradient a second time)."""
    return optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(
        max_backtracking_steps=20, store_grad=False))


def fit_pendulum(n_traj: int, max_iter: int, Q_true=np.diag([1e-4, 0.1]), R_true=1e-3,
                 steps: int = 400, optimizer=None, gradient: str = "forward"):
    Q_true, R_true = np.asarray(Q_true), np.atleast_2d(R_true)
    y, t = pendulum_data(n_traj, steps, jnp.asarray(Q_true), jnp.asarray(R_true))
    x0, P0 = jnp.array([np.pi / 2, 0.0]), 0.1 * jnp.eye(2)
    n_samples = y.shape[0] * y.shape[1]

    def loglik(params, y):
        cfg = E.EKFConfig(DT, params["Q"], params["R"], P0)
        return jnp.sum(E.log_likelihood(E.ekf(PENDULUM, cfg), y, t, x0_hat=x0)) / n_samples

    start = {"Q": 4 * Q_true, "R": R_true / 4}
    res = fit(loglik, start, y, kinds={"Q": "covariance", "R": "covariance"},
              optimizer=lbfgs() if optimizer is None else optimizer, max_iter=max_iter,
              rtol=1e-10, patience=5, print_every=10, gradient=gradient)
    Q, R = np.asarray(res.params["Q"]), np.asarray(res.params["R"])
    errors = {"Q (Frobenius)": np.linalg.norm(Q - Q_true) / np.linalg.norm(Q_true),
              "Q[0,0]": abs(Q[0, 0] / Q_true[0, 0] - 1), "Q[1,1]": abs(Q[1, 1] / Q_true[1, 1] - 1),
              "R": abs(R[0, 0] / R_true[0, 0] - 1)}
    print(f"pendulum: Q true {np.diag(Q_true)} fitted\n{Q}\n  R true {R_true[0, 0]} fitted "
          f"{R[0, 0]:.5g}")
    return res, errors


def torque(t):
    return jnp.stack([2.0 * jnp.sin(2.0 * t), 1.5 * jnp.cos(3.0 * t)])


def fit_arm(n_traj: int, max_iter: int, t_final: float = 3.0, dt: float = 5e-3,
            optimizer=None, gradient: str = "forward"):
    true = {"q": 1.0, "r": 1e-4, "p6": ArmParams().p6}
    sigma = np.diag([true["q"]] * 4 + [true["r"]] * 2)  # w (4,) on f, v (2,) on y
    sc = Scenario(two_link_arm(), (1.0, 1.0, 1.0, 1.0), dt, t_final, "paper", sigma, torque)
    tr = simulate(sc, n_traj)
    y, t, u, dt = tr.y, tr.t, tr.u, sc.dt
    x0, P0 = jnp.ones(4), 0.01 * jnp.eye(4)  # the scenario starts at x0 = (1, 1, 1, 1)
    n_samples = y.shape[0] * y.shape[1]

    def loglik(params, y):
        # paper convention: Q (intensity) = dt Sigma_w, R = Sigma_v (``ekf.noise_statistics``)
        cfg = E.EKFConfig(dt, params["q"] * dt * jnp.eye(4), params["r"] * jnp.eye(2), P0)
        est = E.ekf(two_link_arm(ArmParams(p6=params["p6"])), cfg)  # p1..p7: array leaves
        return jnp.sum(E.log_likelihood(est, y, t, u, x0_hat=x0)) / n_samples

    start = {"q": 3 * true["q"], "r": true["r"] / 3, "p6": 1.5 * true["p6"]}
    res = fit(loglik, start, y, kinds={"q": "positive", "r": "positive", "p6": "positive"},
              optimizer=lbfgs() if optimizer is None else optimizer, max_iter=max_iter,
              rtol=1e-10, patience=5, print_every=10, gradient=gradient)
    got = {k: float(v) for k, v in res.params.items()}
    errors = {k: abs(got[k] / true[k] - 1) for k in true}
    print(f"arm: true {true} fitted { {k: round(v, 6) for k, v in got.items()} }")
    return res, errors


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 trajectories, few iterations")
    ap.add_argument("--plot", default="fit_noise.png", help="the loss curves' figure")
    args = ap.parse_args(argv)
    n_traj = 8 if args.quick else 50
    t0, c0 = time.perf_counter(), time.process_time()
    pend, pend_err = fit_pendulum(n_traj, 5 if args.quick else 200,
                                   steps=50 if args.quick else 400,
                                   optimizer=optax.adam(0.05) if args.quick else None)
    fits = [("pendulum", pend, pend_err, 0.10)]
    if not args.quick:  # the arm: about 25 s of CPU (its compilation about 10)
        arm, arm_err = fit_arm(n_traj, 100)
        fits.append(("arm", arm, arm_err, 0.05))
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    for name, _, errs, target in fits:
        worst = max(errs.values())
        line = ", ".join(f"{k} {100 * v:.2f}%" for k, v in errs.items())
        print(f"{name}: relative errors {line}; worst {100 * worst:.2f}% "
              f"({'within' if worst <= target else 'OUTSIDE'} {100 * target:.0f}%)")
    print(f"total {seconds:.1f} s wall, {cpu:.1f} s CPU")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(fits), figsize=(4.5 * len(fits), 3.5), squeeze=False)
    for ax, (name, res, _, _) in zip(axes[0], fits, strict=True):
        ax.plot(res.losses)
        ax.set(title={"pendulum": "pendulum: Q, R", "arm": "arm: q, r, p6"}[name],
               xlabel="iteration", ylabel="-log-likelihood per sample")
    fig.tight_layout()
    fig.savefig(args.plot, dpi=100)
    print(f"loss curves: {args.plot}")
    return {name: errs for name, _, errs, _ in fits}


if __name__ == "__main__":
    main()
