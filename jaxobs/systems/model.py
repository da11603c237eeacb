"""General state-space models: continuous or discrete time, any measurement function.

    continuous:  x' = f(x, u) + E w                 y_k = h(x_k, u_k) + D w_k
    discrete:    x_{k+1} = F(x_k, u_k) + E w_k      y_k = h(x_k, u_k) + D w_k

``StateSpaceModel`` is what the Kalman-type filters (EKF both forms, IEKF, UKF) take besides a
``ControlAffineSystem`` (the special case f = fbar(x) + Bbar(x) u, h = C x, which the NLPV
observer and the LMI design need). Both answer the same questions (the *model protocol* the
filters read, and nothing else):

    model.time                       "continuous" or "discrete"
    model.dynamics(x, u)             f(x, u) (n,) or F(x, u) (n,)
    model.output(x, u)               h(x, u) (p,)
    model.C                          (p, n) when h is linear (y = C x: the filters' fast path),
                                     None otherwise
    model.E (n, q), model.D (p, q)   noise input maps (truth simulation; noise statistics)
    model.n_states / n_outputs / n_inputs / n_noises, state_names, input_names, name

Conventions: the input u_k is held over [t_k, t_{k+1}) and drives the step from t_k to t_{k+1};
the measurement y_k is taken at t_k (with u_k). For a discrete-time model the filters' Q is the
per-step covariance of E w_k (for a continuous one, an intensity: covariance per unit time).

Callables are static fields (hashed by identity): build a model once and reuse it, so that
``jax.jit`` compiles once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from jaxobs._validation import JaxobsError, check_choice
from jaxobs.systems.base import ModelSizes

TIMES = ("continuous", "discrete")


class StateSpaceModel(ModelSizes):
    """x' = f(x, u) (or x_{k+1} = F(x_k, u_k)) + E w,  y = h(x, u) + D w (module docstring).

    Attributes:
        dynamics: f or F, ((n,), (s,)) -> (n,).
        measurement: h, ((n,), (s,)) -> (p,); None for the linear output C x.
        C: (p, n) output matrix when ``measurement`` is None, else None.
        E: (n, q), D: (p, q) noise input maps (default: separate noises, E = [I 0], D = [0 I]).
        time: "continuous" or "discrete".
        state_names, input_names: labels; name: a label for the model.
    """

    dynamics: Callable = eqx.field(static=True)
    measurement: Callable | None = eqx.field(static=True)
    C: Float[Array, "p n"] | None
    E: Float[Array, "n q"]
    D: Float[Array, "p q"]
    time: str = eqx.field(static=True)
    state_names: tuple[str, ...] = eqx.field(static=True)
    input_names: tuple[str, ...] = eqx.field(static=True)
    name: str = eqx.field(static=True, default="model")

    def __init__(
        self,
        dynamics: Callable,
        *,
        n_states: int,
        measurement: Callable | None = None,
        C=None,
        n_outputs: int | None = None,
        n_inputs: int = 0,
        time: str = "continuous",
        E=None,
        D=None,
        state_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        name: str = "model",
    ):
        check_choice("time", time, TIMES)
        n, s = _check_size("n_states", n_states), _check_size("n_inputs", n_inputs, zero=True)
        if (measurement is None) == (C is None):
            raise JaxobsError("measurement, C: give exactly one (h(x, u), or the matrix of "
                              "y = C x)")
        if C is not None:
            C = jnp.asarray(C, dtype=jnp.float64)
            if C.ndim != 2 or C.shape[1] != n:
                raise JaxobsError(f"C: expected a (p, {n}) matrix, got shape {tuple(C.shape)}")
            p = C.shape[0]
        else:
            p = _output_size(measurement, n, s)
        if n_outputs is not None and n_outputs != p:
            raise JaxobsError(f"n_outputs: expected {p} (the size of h(x, u)), got {n_outputs!r}")
        _check_map("dynamics", dynamics, n, s, (n,))
        if E is None and D is None:
            E = jnp.hstack([jnp.eye(n), jnp.zeros((n, p))])
            D = jnp.hstack([jnp.zeros((p, n)), jnp.eye(p)])
        elif E is None or D is None:
            raise JaxobsError("E, D: give both noise input maps or neither")
        E = jnp.atleast_2d(jnp.asarray(E, dtype=jnp.float64).T).T
        D = jnp.atleast_2d(jnp.asarray(D, dtype=jnp.float64).T).T
        if E.shape[0] != n:
            raise JaxobsError(f"E: expected {n} rows (the state dimension), got shape "
                              f"{tuple(E.shape)}")
        if D.shape != (p, E.shape[1]):
            raise JaxobsError(f"D: expected shape ({p}, {E.shape[1]}), got {tuple(D.shape)}")
        self.dynamics, self.measurement, self.C, self.E, self.D = dynamics, measurement, C, E, D
        self.time = time
        self.state_names = _names("state_names", state_names, n, "x")
        self.input_names = _names("input_names", input_names, s, "u")
        self.name = name

    def output(self, x: Float[Array, " n"], u: Float[Array, " s"] | None = None):
        """h(x, u) (p,); u None means no input (zeros)."""
        if self.measurement is None:
            return self.C @ x
        return self.measurement(x, _input(u, self.n_inputs, x.dtype))

    def with_noise_maps(self, E, D) -> StateSpaceModel:
        """The same model with other noise input maps (E: (n, q), D: (p, q))."""
        return StateSpaceModel(
            self.dynamics, n_states=self.n_states, measurement=self.measurement, C=self.C,
            n_inputs=self.n_inputs, time=self.time, E=E, D=D, state_names=self.state_names,
            input_names=self.input_names, name=self.name)


def dynamics_of(model, use_input: bool = True) -> Callable:
    """f(x, u) (or F) of any model of the protocol; ``use_input`` False (or u None) evaluates it
    at u = 0 (for a control-affine system: the drift alone)."""
    n_inputs = model.n_inputs

    def dynamics(x, u):
        if not use_input or u is None or n_inputs == 0:
            if hasattr(model, "drift"):
                return model.drift(x)
            u = jnp.zeros((n_inputs,), dtype=x.dtype)
        return model.dynamics(x, u)

    return dynamics


def output_of(model, use_input: bool = True) -> Callable:
    """h(x, u) of any model of the protocol (u None or ``use_input`` False: no input)."""

    def output(x, u):
        return model.output(x, u if use_input else None)

    return output


def is_discrete(model) -> bool:
    """Whether ``model`` is a discrete-time model (x_{k+1} = F(x_k, u_k))."""
    return getattr(model, "time", "continuous") == "discrete"


def _input(u, s: int, dtype):
    return jnp.zeros((s,), dtype=dtype) if u is None else u


def _check_size(name: str, value, zero: bool = False) -> int:
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= (0 if zero else 1)
    if not ok:
        kind = "a non-negative" if zero else "a positive"
        raise JaxobsError(f"{name}: expected {kind} integer, got {value!r}")
    return value


def _output_size(h: Callable, n: int, s: int) -> int:
    shape = _eval_map("measurement", h, n, s)
    if len(shape) != 1 or shape[0] == 0:
        raise JaxobsError(f"measurement: expected h(x, u) of shape (p,) with p >= 1, got {shape}")
    return shape[0]


def _check_map(name: str, fn: Callable, n: int, s: int, expected: tuple[int, ...]) -> None:
    shape = _eval_map(name, fn, n, s)
    if shape != expected:
        raise JaxobsError(f"{name}: expected an output of shape {expected} for x of shape "
                          f"({n},), got {shape}")


def _eval_map(name: str, fn: Callable, n: int, s: int) -> tuple[int, ...]:
    if not callable(fn):
        raise JaxobsError(f"{name}: expected a function (x, u) -> array, got {fn!r}")
    spec = (jax.ShapeDtypeStruct((n,), jnp.float64), jax.ShapeDtypeStruct((s,), jnp.float64))
    try:
        out = jax.eval_shape(fn, *spec)
    except Exception as exc:  # noqa: BLE001 - any failure to trace the user's function is bad input
        raise JaxobsError(f"{name}: fails on x of shape ({n},), u of shape ({s},): "
                          f"{type(exc).__name__}: {exc}".splitlines()[0]) from None
    return tuple(getattr(out, "shape", ()))


def _names(label: str, names, size: int, prefix: str) -> tuple[str, ...]:
    names = tuple(names) if names is not None else tuple(f"{prefix}{i + 1}" for i in range(size))
    if len(names) != size:
        raise JaxobsError(f"{label}: expected {size} names, got {len(names)}")
    return names
