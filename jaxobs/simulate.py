"""Truth simulation: scenarios, noise conventions, and trajectories batched over seeds.

Noise conventions (``Scenario.noise``), with w_k ~ N(0, noise_cov) of dimension q = E.shape[1]:

- ``paper``: x_{k+1} = x_k + dt (f(x_k, u_k) + E w_k) and y_k = C x_k + D w_k, the same draw
  w_k in both (so a shared scalar noise, E = 1_4 and D = 1_2, enters state and output alike).
  The per-step process covariance is dt^2 E noise_cov E^T (an intensity of noise_cov * dt).
  This is the reading that matches the paper's EKF numbers (PAPER-NOTES.md).
- ``sde``: dx = f(x, u) dt + E dW with E[dW dW^T] = noise_cov dt (a diffrax SDE solved by
  Euler-Maruyama on the grid); y_k = C x_k + D v_k with v_k ~ N(0, noise_cov) drawn independently.
- ``none``: a diffrax ODE solve (Dopri8, rtol 1e-12, atol 1e-13) sampled on the grid; y = C x.

**General models** (``systems.model.StateSpaceModel``; the same conventions through f(x, u) and
h(x, u)): a continuous-time model steps x_{k+1} = Phi(x_k, u_k) + dt E w_k in the paper
convention, Phi the transition of ``Scenario.scheme`` with ``Scenario.substeps`` steps (Euler,
one step by default: exactly x_k + dt (f + E w_k)), and y_k = h(x_k, u_k) + D w_k; the ``sde``
and ``none`` conventions integrate f as above. A discrete-time model steps x_{k+1} = F(x_k, u_k)
+ E w_k ("paper": w_k also in y_k = h + D w_k; "none": noise-free; "sde" is refused). Such a
scenario runs the per-seed path (``_simulate_one`` under ``vmap``) with the same Philox draws as
the arm's seeds-last path (``random.normal_block``).

Random numbers (``Scenario.generator``): ``"philox"`` (the default) draws the paper convention's
w_k from ``jaxobs.random`` (Philox2x32-10 keyed by (seed, step, draw), Box-Muller without libm
calls), computed seeds-last in the same scan as the Euler recursion (``paper_blocks``; with
several local devices, e.g. ``jax_num_cpu_devices``, one share of the seeds per device);
``"threefry"`` is the earlier path, ``jax.random.normal(jax.random.PRNGKey(s), (N+1, q))`` per
seed, kept to reproduce earlier numbers. The ``sde`` convention always uses threefry keys (diffrax's
Brownian path takes a JAX key). Either way the same seed gives the same bits whatever the batch,
chunk or device count.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxobs._validation import (
    JaxobsError,
    check_choice,
    check_pd,
    check_shape,
    device_array,
    steps_for,
)
from jaxobs.estimators.integrate import SCHEMES, check_positive_int, tableau_for, transition
from jaxobs.systems.base import ControlAffineSystem
from jaxobs.systems.model import StateSpaceModel, dynamics_of, is_discrete

NOISE_CONVENTIONS = ("paper", "sde", "none")


def zero_input(n_inputs: int) -> Callable:
    """u(t) = 0 in R^n_inputs."""

    def u(t):
        return jnp.zeros((n_inputs,), dtype=jnp.float64)

    return u


class Scenario(eqx.Module):
    """What is simulated: system, initial state, input, time grid and noise.

    Attributes:
        system: the plant.
        x0: (n,) initial state.
        dt: sample time (measurements on every sample).
        t_final: final time, a whole number of dt.
        noise: one of "paper", "sde", "none" (module docstring).
        noise_cov: (q, q) covariance of w (q = system.E.shape[1]); noise_sqrt its square root.
        input: u(t), scalar t -> (s,); default zero.
        generator: "philox" (default) or "threefry" (module docstring).
        scheme, substeps: how a continuous-time model is stepped between samples in the paper
            convention (``integrate.SCHEMES``; default one Euler step, module docstring).
    """

    system: ControlAffineSystem | StateSpaceModel
    x0: Float[Array, " n"]
    dt: float = eqx.field(static=True)
    t_final: float = eqx.field(static=True)
    noise: str = eqx.field(static=True)
    noise_cov: Float[Array, "q q"]
    noise_sqrt: Float[Array, "q q"]
    input: Callable = eqx.field(static=True)
    generator: str = eqx.field(static=True)
    scheme: str = eqx.field(static=True)
    substeps: int = eqx.field(static=True)

    def __init__(
        self,
        system: ControlAffineSystem | StateSpaceModel,
        x0,
        dt: float,
        t_final: float,
        noise: str = "paper",
        noise_cov=None,
        input: Callable | None = None,
        generator: str = "philox",
        *,
        scheme: str = "euler",
        substeps: int = 1,
    ):
        from jaxobs.random import GENERATORS

        if not isinstance(system, (ControlAffineSystem, StateSpaceModel)):
            raise JaxobsError(f"system: expected a ControlAffineSystem or a StateSpaceModel, "
                              f"got {type(system).__name__}")
        n, q = system.n_states, system.n_noises
        x0 = device_array(x0)
        check_shape("x0", x0, (n,))
        steps_for(dt, t_final)
        check_choice("noise", noise, NOISE_CONVENTIONS)
        check_choice("generator", generator, GENERATORS)
        check_choice("scheme", scheme, SCHEMES)
        substeps = check_positive_int("substeps", substeps)
        if noise == "sde" and is_discrete(system):
            raise JaxobsError("noise: 'sde' needs a continuous-time model, got a discrete-time "
                              "one (use 'paper': x_{k+1} = F(x_k, u_k) + E w_k, or 'none')")
        if noise_cov is None:
            noise_cov = np.zeros((q, q)) if noise == "none" else np.eye(q)
        noise_cov = np.atleast_2d(np.asarray(noise_cov, dtype=float))
        if noise_cov.shape == (1, 1) and q > 1:
            noise_cov = noise_cov[0, 0] * np.eye(q)
        check_shape("noise_cov", noise_cov, (q, q))
        check_pd("noise_cov", noise_cov, semidefinite=True)
        self.system = system
        self.x0 = x0
        self.dt = float(dt)
        self.t_final = float(t_final)
        self.noise = noise
        self.noise_cov = device_array(noise_cov)
        self.noise_sqrt = _noise_sqrt(noise_cov)
        self.input = input if input is not None else zero_input(system.n_inputs)
        self.generator = generator
        self.scheme = scheme
        self.substeps = substeps

    @property
    def n_steps(self) -> int:
        return steps_for(self.dt, self.t_final)

    @property
    def times(self) -> Float[Array, " N1"]:
        return jnp.arange(self.n_steps + 1) * self.dt

    def inputs(self) -> Float[Array, "N1 s"]:
        """u on the grid, (N+1, s)."""
        return jax.vmap(self.input)(self.times).reshape(self.n_steps + 1, self.system.n_inputs)


@eqx.filter_jit
def grid_of(scenario: Scenario) -> tuple[Array, Array]:
    """``scenario.times`` (N+1,) and ``scenario.inputs()`` (N+1, s) as one compiled program
    (outside a trace, each of their operations would compile one of its own)."""
    return scenario.times, scenario.inputs()


class Trajectory(NamedTuple):
    """Simulated truth: t (N+1,), x (S, N+1, n), y (S, N+1, p), u (N+1, s), seeds (S,)."""

    t: Array
    x: Array
    y: Array
    u: Array
    seeds: Array


def paper_scenario(
    *,
    noise: str = "paper",
    dt: float = 0.001,
    t_final: float = 15.0,
    x0: Sequence[float] = (1.0, 1.0, 1.0, 1.0),
    noise_maps: str = "separate",
    variance: float = 0.1,
    system: ControlAffineSystem | None = None,
    input: Callable | None = None,
    generator: str = "philox",
) -> Scenario:
    """The paper's scenario: the two-link arm from x0 = (1,1,1,1), u = 0, dt = 1e-3, T = 15 s.

    noise_maps "separate" (the EKF section: w ~ N(0, 0.1 I4) on the state derivative,
    v ~ N(0, 0.1 I2) on the output) or "shared" (the NLPV section: one scalar w ~ N(0, 0.1),
    E = 1_4, D = 1_2).
    """
    from jaxobs.systems.two_link_arm import two_link_arm

    system = system if system is not None else two_link_arm(noise=noise_maps)
    q = system.n_noises
    return Scenario(system, x0, dt, t_final, noise, variance * np.eye(q), input, generator)


def seed_keys(seeds) -> Array:
    """PRNG keys for integer seeds, (S,) -> (S, 2)."""
    seeds = jnp.asarray(seeds)
    return jax.vmap(jax.random.PRNGKey)(seeds)


def _as_seeds(seeds) -> np.ndarray:
    if isinstance(seeds, (int, np.integer)):
        if seeds < 1:
            raise JaxobsError(f"seeds: expected at least 1 seed, got {seeds}")
        return np.arange(int(seeds))
    arr = np.asarray(seeds)
    if arr.ndim != 1 or arr.size < 1 or not np.issubdtype(arr.dtype, np.integer):
        raise JaxobsError(f"seeds: expected a positive count or a 1-d array of ints, got {seeds!r}")
    return arr


def _noise_sqrt(cov) -> Array:
    """S with S S^T = cov, also for semidefinite cov (noise-free components)."""
    cov = np.asarray(cov)
    w, v = np.linalg.eigh(cov)
    return device_array(v * np.sqrt(np.clip(w, 0, None)))


def outputs_of(system, x, u):
    """y = h(x_k, u_k) over a trajectory x (N+1, n), u (N+1, s): x C^T for a linear output."""
    C = getattr(system, "C", None)
    if C is not None:
        return x @ C.T
    return jax.vmap(system.output)(x, u)


def _simulate_one(scenario: Scenario, key, t, u, z=None):
    """One seed: x (N+1, n), y (N+1, p). ``z`` (N+1, q): the paper convention's standard normal
    draws (Philox, ``random.normal_block``); None draws them from ``key`` (threefry)."""
    sys = scenario.system
    n_steps = scenario.n_steps
    dt = scenario.dt
    q = sys.n_noises
    chol = scenario.noise_sqrt
    f = dynamics_of(sys)
    discrete = is_discrete(sys)
    k_meas, k_proc = jax.random.split(key)
    if scenario.noise == "paper":
        if z is None:
            z = jax.random.normal(key, (n_steps + 1, q))
        proc = z @ (sys.E @ chol).T  # (N+1, n): E w_k
        meas = z @ (sys.D @ chol).T  # (N+1, p): D w_k, the same draw
        if discrete:
            def advance(x, uk, ek):
                return f(x, uk) + ek
        elif scenario.scheme == "euler" and scenario.substeps == 1:
            def advance(x, uk, ek):
                return x + dt * (f(x, uk) + ek)
        else:
            phi = transition(f, dt, tableau_for(scenario.scheme, "scheme"), scenario.substeps)

            def advance(x, uk, ek):
                return phi(x, uk) + dt * ek

        def step(x, inp):
            uk, ek = inp
            return advance(x, uk, ek), x

        x_last, xs = jax.lax.scan(step, scenario.x0, (u[:-1], proc[:-1]))
        x = jnp.concatenate([xs, x_last[None]], axis=0)
        return x, outputs_of(sys, x, u) + meas
    if discrete:  # noise-free iteration of the map
        x_last, xs = jax.lax.scan(lambda x, uk: (f(x, uk), x), scenario.x0, u[:-1])
        x = jnp.concatenate([xs, x_last[None]], axis=0)
        return x, outputs_of(sys, x, u)
    import diffrax  # here, not at the top: only the sde and none conventions use it

    if scenario.noise == "sde":
        brownian = diffrax.UnsafeBrownianPath(shape=(q,), key=k_proc)
        drift = diffrax.ODETerm(lambda s, x, args: f(x, scenario.input(s)))
        diffusion = diffrax.ControlTerm(lambda s, x, args: sys.E @ chol, brownian)
        sol = diffrax.diffeqsolve(
            diffrax.MultiTerm(drift, diffusion),
            diffrax.Euler(),
            t0=0.0,
            t1=scenario.t_final,
            dt0=dt,
            y0=scenario.x0,
            saveat=diffrax.SaveAt(ts=t),
            max_steps=n_steps + 2,
            stepsize_controller=diffrax.ConstantStepSize(),
            adjoint=diffrax.ForwardMode(),
        )
        x = sol.ys
        v = jax.random.normal(k_meas, (n_steps + 1, q)) @ chol.T
        return x, outputs_of(sys, x, u) + v @ sys.D.T
    # none: tight adaptive ODE solve sampled on the grid
    term = diffrax.ODETerm(lambda s, x, args: f(x, scenario.input(s)))
    sol = diffrax.diffeqsolve(
        term,
        diffrax.Dopri8(),
        t0=0.0,
        t1=scenario.t_final,
        dt0=dt,
        y0=scenario.x0,
        saveat=diffrax.SaveAt(ts=t),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-13),
        max_steps=max(16 * n_steps, 4096),
    )
    x = sol.ys
    return x, outputs_of(sys, x, u)


#: time steps whose noise is drawn in one fused loop before the Euler steps that use it
NOISE_BLOCK = 64


def constant_rows(m) -> tuple:
    """A small numpy matrix as nested tuples of floats: trace-time constants (zeros skipped)."""
    return tuple(tuple(float(v) for v in row) for row in np.asarray(m, dtype=float))


def rows_times(m: tuple, z) -> list:
    """Rows of m @ z for a constant matrix m (``constant_rows``) and z (c, S): r arrays (S,),
    the zero entries skipped (an all-zero row gives zeros)."""
    out = []
    for row in m:
        terms = [v * z[j] if v != 1.0 else z[j] for j, v in enumerate(row) if v != 0.0]
        out.append(sum(terms[1:], terms[0]) if terms else jnp.zeros_like(z[0]))
    return out


def seeds_last_field(system: ControlAffineSystem, n_seeds: int) -> Callable:
    """f(x (n, S), u (s,)) -> (n, S): the vector field on seeds-last arrays. On the CPU backend
    it runs through the EKF's fusion plan (``_batch.staged``: vectorized float64 sin and cos,
    each transcendental once per seed); elsewhere it is a plain ``vmap``."""
    vf = jax.vmap(system.vector_field, in_axes=(1, None), out_axes=1)
    if jax.default_backend() != "cpu":
        return vf
    from jaxobs._fastpath.fusion import staged

    return staged(vf, jax.ShapeDtypeStruct((system.n_states, n_seeds), jnp.float64),
                  jax.ShapeDtypeStruct((system.n_inputs,), jnp.float64))


def block_keys(key, steps: int) -> tuple:
    """The Philox key words of ``key`` (``jaxobs.random.seed_key``, S seeds) tiled for a block of
    ``steps`` time steps, and each entry's step offset: ((lo, hi), offsets), each (steps * S,)."""
    n_seeds = key[0].shape[0]
    return tuple(jnp.tile(k, steps) for k in key), jnp.repeat(jnp.arange(steps), n_seeds)


def block_pairs(tiled, start, n_pairs: int) -> list:
    """The noise pairs of time steps start..start+T-1 (``tiled`` = ``block_keys(key, T)``): one
    complex (T * S,) array per pair, step-major (``jaxobs.random.normal_pairs``)."""
    from jaxobs.random import normal_pairs

    flat, offsets = tiled
    return normal_pairs(flat, start + offsets, n_pairs)


def euler_step(scenario: Scenario, maps, n_seeds: int) -> Callable:
    """The paper convention's step on seeds-last arrays: (x (n, S), pairs, u (s,)) -> (x_next
    (n, S), y (p, S)), with ``pairs`` this step's noise (complex (S,) arrays, draw 2j the real
    part of pair j) and ``maps`` = ``noise_maps(scenario)``: x_next = x + dt (f(x, u) + E w),
    y = C x + D w."""
    ec, dc, c = maps
    sys = scenario.system
    n, q, dt = sys.n_states, sys.n_noises, scenario.dt
    field = seeds_last_field(sys, n_seeds)

    def step(x, pairs, uk):
        zk = [part(a) for a in pairs for part in (jnp.real, jnp.imag)][:q]
        e = rows_times(ec, zk)
        f = field(x, uk)
        x_next = jnp.stack([x[r] + dt * (f[r] + e[r]) for r in range(n)])
        y = jnp.stack([a + d for a, d in zip(rows_times(c, x), rows_times(dc, zk), strict=True)])
        return x_next, y

    return step


@eqx.filter_jit
def _paper_seeds_last(scenario: Scenario, key, maps):
    """The paper convention with Philox draws: x, y seeds-first (S, N+1, n), (S, N+1, p), each
    device simulating its share of the seeds (``parallel.per_device``, ``paper_blocks``)."""
    from jaxobs.parallel import per_device

    return per_device(lambda k: paper_blocks(scenario, k, maps), key)


def paper_blocks(scenario: Scenario, key, maps) -> tuple:
    """x (S, N+1, n) and y (S, N+1, p) of the seeds of ``key`` (``random.seed_key``), traced.

    One scan over blocks of T = ``NOISE_BLOCK`` steps: the block's draws (one complex (T, S) array
    per pair, ``block_pairs``), T Euler steps on seeds-last states (n, S) (``euler_step``), and
    the block's states and outputs (stacked (T, .) into two block buffers carried from block to
    block, which a scan's own stacking would zero every block) transposed to (S, T, .) and
    written into the seeds-first result buffers. When T does not divide N+1 the last block
    starts T steps before the end, from the state stored there, and recomputes the steps it
    overlaps (the same operations on the same draws: the same bits), so every block is a whole
    one. ``maps`` = (E sqrt(cov), D sqrt(cov), C) as ``constant_rows``, so structural zeros
    cost nothing.
    """
    sys = scenario.system
    n_seeds = key[0].shape[0]
    n, p, q = sys.n_states, sys.n_outputs, sys.n_noises
    n1 = scenario.n_steps + 1
    T = min(NOISE_BLOCK, n1)
    u = scenario.inputs()
    step = euler_step(scenario, maps, n_seeds)
    tiled = block_keys(key, T)

    def euler(carry, inp):
        x, xb, yb = carry
        zp, uk, k = inp
        x_next, y = step(x, zp, uk)
        return (x_next, *(jax.lax.dynamic_update_index_in_dim(buf, v, k, 0)
                          for buf, v in ((xb, x), (yb, y)))), None

    def block(carry, b):
        x, xs, ys, xb, yb = carry
        start = jnp.minimum(b * T, n1 - T)
        if n1 % T:  # the last block: its first state is stored, T - (N+1) % T steps back
            stored = jax.lax.dynamic_index_in_dim(xs, start, axis=1, keepdims=False)
            x = jnp.where(start < b * T, stored.T, x)
        pairs = [zp.reshape(T, n_seeds) for zp in block_pairs(tiled, start, -(-q // 2))]
        ub = jax.lax.dynamic_slice_in_dim(u, start, T)
        (x, xb, yb), _ = jax.lax.scan(euler, (x, xb, yb), (pairs, ub, jnp.arange(T)))
        xs, ys = (jax.lax.dynamic_update_slice_in_dim(buf, jnp.transpose(blk, (2, 0, 1)), start,
                                                      axis=1)
                  for buf, blk in ((xs, xb), (ys, yb)))
        return (x, xs, ys, xb, yb), None

    x0 = jnp.broadcast_to(scenario.x0[:, None], (n, n_seeds))
    bufs = (jnp.zeros((n_seeds, n1, n)), jnp.zeros((n_seeds, n1, p)))
    stacks = (jnp.zeros((T, n, n_seeds)), jnp.zeros((T, p, n_seeds)))  # one block's x, y
    (_, xs, ys, _, _), _ = jax.lax.scan(block, (x0, *bufs, *stacks), jnp.arange(-(-n1 // T)))
    return xs, ys


def noise_maps(scenario: Scenario) -> tuple:
    """(E sqrt(cov), D sqrt(cov), C) of ``scenario`` as ``constant_rows`` (for the fast path)."""
    sys, chol = scenario.system, np.asarray(scenario.noise_sqrt)
    return (constant_rows(np.asarray(sys.E) @ chol), constant_rows(np.asarray(sys.D) @ chol),
            constant_rows(sys.C))


@eqx.filter_jit
def _simulate_batch(scenario: Scenario, keys, z=None):
    t = scenario.times
    u = scenario.inputs()
    if z is None:
        x, y = jax.vmap(lambda k: _simulate_one(scenario, k, t, u))(keys)
    else:
        x, y = jax.vmap(lambda k, zz: _simulate_one(scenario, k, t, u, zz))(keys, z)
    return t, x, y, u


def has_fast_path(scenario: Scenario) -> bool:
    """Whether ``scenario`` runs the seeds-last Philox path: the paper convention of a
    control-affine system with linear output, one Euler step per sample."""
    return (scenario.noise == "paper" and scenario.generator == "philox"
            and isinstance(scenario.system, ControlAffineSystem)
            and scenario.scheme == "euler" and scenario.substeps == 1)


def simulate(scenario: Scenario, seeds: int | Sequence[int] = 1) -> Trajectory:
    """Simulate ``scenario`` for each seed; ``seeds`` is a count S (seeds 0..S-1) or the ints.

    Returns a ``Trajectory`` with x (S, N+1, n) and y (S, N+1, p); jit-compiled, vmapped over
    seeds, one ``lax.scan`` (or one diffrax solve) over time.
    """
    from jaxobs.parallel import shard_seeds

    seed_arr = _as_seeds(seeds)
    if has_fast_path(scenario):
        from jaxobs.random import seed_key

        x, y = _paper_seeds_last(scenario, shard_seeds(seed_key(seed_arr)), noise_maps(scenario))
        return Trajectory(scenario.times, x, y, scenario.inputs(), jnp.asarray(seed_arr))
    z = None
    if scenario.noise == "paper" and scenario.generator == "philox":  # a general model
        from jaxobs.random import normal_block

        z = shard_seeds(normal_block(seed_arr, scenario.n_steps + 1, scenario.system.n_noises))
    t, x, y, u = _simulate_batch(scenario, shard_seeds(seed_keys(seed_arr)), z)
    return Trajectory(t, x, y, u, jnp.asarray(seed_arr))
