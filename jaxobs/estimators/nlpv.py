"""The NLPV observer of the paper, with the gain L(theta) of a saved design.

    x^' = A(theta) x^ + G(theta) f(x^) + B(theta) u + L(theta) (y - C x^),
    L(theta) = L0 + sum_j theta_{g_j} L_j                     (``Design.L``, ``gain_indices``)

with theta computed from the measured output (``NLPVEmbedding.scheduling_from_output``), as the
paper argues: theta depends on measured states only.

**Time stepping.** Between samples the measurement y_k (and so theta_k = theta(y_k), L_k) is held.
A design solved as printed has gains of 1e4..1e5 (``jaxobs.design.nlpv_lmi``: about 4e5); its
stiffest output-error mode sits at dt lambda = -1.65 for dt = 1 ms, next to forward Euler's
stability limit of -2, and beyond it from dt = 2 ms on, where forward Euler of the observer ODE
explodes (tests/estimators/test_nlpv.py). The step is split in two (Lie splitting):

1. the injection x^' = L_k (y_k - C x^), linear with constant coefficients over the interval,
   by one backward-Euler step: x+ = x^ + L_k (I/dt + C L_k)^-1 (y_k - C x^) (only a p x p solve,
   by the Woodbury identity). It is A-stable and L-stable, so any gain size is taken: the
   output error is multiplied by (I + dt C L_k)^-1, whose eigenvalues lie inside the unit disc for
   every eigenvalue of C L_k with positive real part, however large, and tend to 0 for stiff ones
   (the estimate is then pinned to the measurement, which is what a stiff observer does). Where
   the estimate agrees with the measurement the injection vanishes, so its first-order error never
   biases a converged estimate; it only shapes the transient and the noise response. x+ is the
   step's estimate of x(t_k).
2. the model part x^' = A(theta) x^ + G(theta) f(x^) + B(theta) u_k by the tableau of a diffrax
   fixed-step solver (``NLPVConfig.solver``, default Tsit5, ``substeps`` steps per interval;
   ``integrate.propagate``). Between
   samples theta follows the output: with ``scheduling="propagated"`` (default) theta(t) =
   theta(y_k + C (x^(t) - x+)), the measured output carried forward by the observer's own
   prediction of its change. On the noise-free truth it equals theta(x(t)), so the truth is a
   fixed point of the discrete observer up to the solver's truncation error (1e-15 per step for
   Tsit5 at dt = 1e-3) and the error converges to round-off. ``"hold"`` keeps theta = theta(y_k)
   over the interval (zero-order hold), which leaves an error floor of order dt |theta'|.

The split step is not unconditionally stable (the injection and the model part do not commute
when the velocity gains are large): the spectral radius of its linearization over the theta box
is 0.9993 (design as printed) and 0.9991 (gain bound 100) at dt = 1 ms and 0.997 / 0.995 at
5 ms; the gains printed in the paper, for which A - L C itself has eigenvalues with real part
~1e3 at parts of the box, converge on the paper's trajectory at 1 ms and diverge at 5 ms.

``nlpv_observer`` is the per-seed ``Estimator``; ``nlpv_observer_seeds_last`` its seeds-last
layout for Monte Carlo, derived from the same step (``_batching.run.seeds_last_of``: the model
A(theta) x + G(theta) f(x) evaluated entry by entry, the design's constant matrices folded).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError, check_choice, check_positive
from jaxobs.design.io import Design
from jaxobs.estimators._batching.run import SeedsLastEstimator, seeds_last_of
from jaxobs.estimators.base import Estimator, StepOutput
from jaxobs.estimators.integrate import SOLVERS, check_positive_int, propagate, tableau_for
from jaxobs.estimators.linalg import small_inverse, stage
from jaxobs.systems.base import control_affine_system_of

SCHEDULING = ("propagated", "hold")


class NLPVConfig(NamedTuple):
    """dt: sample time; solver: a diffrax fixed-step solver name (``ekf.SOLVERS``); substeps:
    solver steps per sample interval; scheduling: "propagated" or "hold" (module docstring)."""

    dt: float
    solver: str = "tsit5"
    substeps: int = 1
    scheduling: str = "propagated"


def nlpv_config(dt: float, *, solver: str = "tsit5", substeps: int = 1,
                scheduling: str = "propagated") -> NLPVConfig:
    """A checked ``NLPVConfig``."""
    check_positive("dt", dt)
    check_choice("solver", solver, tuple(SOLVERS))
    check_choice("scheduling", scheduling, SCHEDULING)
    return NLPVConfig(float(dt), solver, check_positive_int("substeps", substeps), scheduling)


def check_design(embedding, design: Design) -> None:
    """Raise ``JaxobsError`` unless ``design`` fits ``embedding`` (sizes, C, theta, gains)."""
    sys = control_affine_system_of(embedding, "the NLPV observer")
    n, p = sys.n_states, sys.n_outputs
    if not isinstance(design, Design):
        raise JaxobsError(f"design: expected a jaxobs.design.io.Design, got "
                          f"{type(design).__name__}")
    if embedding.scheduling_from_output is None:
        raise JaxobsError("embedding: scheduling_from_output is None; the NLPV observer needs "
                          "theta as a function of the measured output y")
    where = f"design (method {design.method!r}, system {design.system!r})"
    if design.C.shape != (p, n):
        raise JaxobsError(f"{where}: C has shape {design.C.shape}, the system "
                          f"{sys.name!r} has C of shape {(p, n)} (n={n} states, p={p} outputs)")
    if not np.allclose(design.C, np.asarray(sys.C), rtol=0, atol=1e-12):
        raise JaxobsError(f"{where}: C differs from the system {sys.name!r}'s output matrix")
    if tuple(design.theta_names) != tuple(embedding.theta_names):
        raise JaxobsError(f"{where}: theta_names {list(design.theta_names)} do not match the "
                          f"embedding's {list(embedding.theta_names)}")
    expect = tuple(embedding.theta_names[i] for i in embedding.gain_parameters)
    if tuple(design.gain_parameters) != expect:
        raise JaxobsError(f"{where}: gain_parameters {list(design.gain_parameters)} do not "
                          f"match the embedding's {list(expect)}")
    for j, Lj in enumerate(design.L):
        if Lj.shape != (n, p):
            raise JaxobsError(f"{where}: L[{j}] has shape {Lj.shape}, expected {(n, p)}")
        if not np.all(np.isfinite(Lj)):
            raise JaxobsError(f"{where}: L[{j}] holds NaN or inf")
    if not design.feasible:
        raise JaxobsError(f"{where}: the design is not feasible (status {design.status!r}); "
                          "there is no gain to run")


#: The gains printed in the paper's numerical section (L0, L1 x 1e4; L2, L3 x 1e3).
PAPER_GAINS = (
    1e4 * np.array([[0.0130, -0.0129], [-0.0058, 0.0059], [0.4528, -0.4527], [-1.4347, 1.4348]]),
    1e4 * np.array([[0.0116, -0.0116], [-0.0041, 0.0041], [0.1301, -0.1301], [-1.1561, 1.1561]]),
    1e3 * np.array([[-0.8358, 0.8360], [0.4481, -0.4479], [-165.3136, 165.3139],
                    [628.5105, -628.5112]]),
    1e3 * np.array([[-0.0282, 0.0281], [0.1353, -0.1354], [-90.4052, 90.4064],
                    [304.1313, -304.1381]]),
)


def paper_gains_design(embedding) -> Design:
    """The paper's printed gains L0..L3 as a ``Design`` for the arm's embedding.

    Only the gains and sqrt(mu) = 3.6085e-5 are printed: P, M, R are NaN, ``verified`` is
    False. For running the observer as the paper did, not a certificate.
    """
    sys = embedding.system
    n, p, q = sys.n_states, sys.n_outputs, sys.n_noises
    nan = np.full((n, n), np.nan)
    g = len(embedding.gain_parameters)
    if g != 3 or (n, p) != (4, 2):
        raise JaxobsError("embedding: the paper's gains are for the two-link arm (n=4, p=2, "
                          f"three gain parameters), got n={n}, p={p}, {g} gain parameters")
    return Design(
        method="paper-printed", status="printed", feasible=True, verified=False,
        mu=3.6085e-5**2, sigma=float("nan"), theta_names=tuple(embedding.theta_names),
        theta_bounds={}, gain_parameters=tuple(embedding.theta_names[i]
                                               for i in embedding.gain_parameters),
        gamma=np.zeros((0, n)), E=np.asarray(sys.E), D=np.asarray(sys.D), C=np.asarray(sys.C),
        P=nan, M=np.zeros((0, 0)), R=tuple(np.full((n, p), np.nan) for _ in range(g + 1)),
        L=tuple(np.asarray(Lj, dtype=float) for Lj in PAPER_GAINS), max_vertex_eig=float("nan"),
        solve_seconds=0.0, system=sys.name, notes=f"gains as printed in the paper; q={q}",
    )


def _vector_field(embedding, use_input: bool, scheduling: str):
    """x, (anchor or theta), u -> A(theta) x + G(theta) f(x) [+ B(theta) u] for one seed."""
    C = jnp.asarray(embedding.system.C)
    theta_out = embedding.scheduling_from_output
    with_u = use_input and embedding.system.n_inputs > 0

    def vf(x, src, u):
        theta = theta_out(C @ x + src) if scheduling == "propagated" else src
        out = embedding.A(theta) @ x + embedding.G(theta) @ embedding.nonlinearity(x)
        if with_u and u is not None:
            out = out + embedding.B(theta) @ u
        return out

    return vf


def nlpv_observer(embedding, design: Design, config: NLPVConfig, *,
                  use_input: bool = True) -> Estimator:
    """The NLPV observer as a plain ``Estimator`` (module docstring).

    Step k: theta_k = theta(y_k), injection with L(theta_k) (backward Euler), report x+ as the
    estimate of x(t_k), then the model part to t_{k+1} (``integrate.propagate`` with the
    tableau of ``config.solver``). ``use_input=False`` drops B(theta) u (exact for a zero
    input). Diagnostics: innovation y_k - C x^ (p,), theta (n_theta,).

    Missing outputs (``Observation.mask`` (p,) False: a NaN in y) inject nothing: their rows of
    the injection L (y - C x^) are dropped (backward Euler of x^' = L M (y - C x^), M the
    present rows: x+ = x^ + L (I/dt + M C L)^-1 M (y - C x^)), and theta and the propagated
    scheduling read the prediction C x^ in their place. A sample with every output missing is
    a pure prediction (open loop). Without a mask the step is traced as before.
    """
    check_design(embedding, design)
    sys = embedding.system
    C = jnp.asarray(sys.C)
    p = sys.n_outputs
    Ls = jnp.asarray(design.gain_stack())
    gidx = jnp.asarray(design.gain_indices(), dtype=int)
    theta_out = embedding.scheduling_from_output
    vf = _vector_field(embedding, use_input, config.scheduling)
    tab = tableau_for(config.solver)
    dt = config.dt

    def init(x0):
        return x0

    def step(x, obs):
        y, Cm = obs.y, C
        if obs.mask is not None:  # missing outputs: the prediction C x^ in their place
            y = jnp.where(obs.mask, obs.y, C @ x)
            Cm = jnp.where(obs.mask[:, None], C, 0.0)
        theta = theta_out(y)
        L = Ls[0] + jnp.tensordot(theta[gidx], Ls[1:], axes=1)
        r = y - C @ x
        xp = stage(x + L @ (small_inverse(jnp.eye(p) / dt + Cm @ L) @ r))
        src = y - C @ xp if config.scheduling == "propagated" else theta
        xn = propagate(lambda z: vf(z, src, obs.u), xp, dt, tab, config.substeps)
        return xn, StepOutput(xp, {"innovation": r, "theta": theta})

    return Estimator(init, step, sys.n_states, sys.n_outputs, sys.n_inputs, "nlpv",
                     dt=config.dt, accepts=("mask",))


def nlpv_observer_seeds_last(embedding, design: Design, config: NLPVConfig, *,
                             use_input: bool = True) -> SeedsLastEstimator:
    """``nlpv_observer`` in the seeds-last layout (run with ``_batching.run.run_seeds_last``),
    derived from its per-seed step (``_batching.run.seeds_last_of``)."""
    return seeds_last_of(nlpv_observer(embedding, design, config, use_input=use_input))
