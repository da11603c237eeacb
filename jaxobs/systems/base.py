"""What is estimated: control-affine systems and their (N)LPV embeddings, as pytrees.

A system is plain data plus pure functions:

    x' = fbar(x) + Bbar(x) u + E w,        y = C x + D w

and an embedding rewrites the same vector field with scheduling parameters,

    NLPV:        x' = A(theta) x + G(theta) f(x) + B(theta) u,    theta = theta(x)
    quasi-LPV:   x' = A(rho) x + B(rho) u,                          rho = rho(x)

where each matrix is *multi-affine* in the parameters: a sum of constant matrices weighted by
products of distinct parameters (``ParameterMatrix``). That structure is what the LMI design
needs: a multi-affine function on a box is the multilinear interpolation of its vertex values,
so an LMI that is affine in the matrices holds on the whole box once it holds at the vertices.

Callables are static fields (hashed by identity): build a system once and reuse it, so that
``jax.jit`` compiles once. A control-affine system's drift and input matrix are pytrees
(``pytree_function``): a ``jax.tree_util.Partial(f, params)`` keeps ``params`` as leaves (the
arm's p1..p7), so new values of the same shapes reuse a compiled run and ``jax.grad`` /
``jax.vmap`` reach them; a plain function is wrapped with no leaves (compared by identity).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial
from jaxtyping import Array, Float

from jaxobs._validation import JaxobsError, device_array

Monomial = tuple[int, ...]


def pytree_function(fn: Callable) -> Callable:
    """``fn`` as a pytree: itself when it is one (a ``jax.tree_util.Partial``, an
    ``eqx.Module``), else ``Partial(fn)`` (no leaves; its treedef compares ``fn`` by identity)."""
    if isinstance(fn, (Partial, eqx.Module)):
        return fn
    return Partial(fn)


def _zero_input(t):
    return jnp.zeros((0,))


class ModelSizes(eqx.Module):
    """The sizes every model reads off its noise maps E (n, q), D (p, q) and input names."""

    @property
    def n_states(self) -> int:
        return self.E.shape[0]

    @property
    def n_outputs(self) -> int:
        return self.D.shape[0]

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @property
    def n_noises(self) -> int:
        return self.E.shape[1]


class ControlAffineSystem(ModelSizes):
    """x' = drift(x) + input_matrix(x) u + E w,  y = C x + D w.

    Attributes:
        drift: fbar, (n,) -> (n,); a pytree (``pytree_function``: the arrays of a
            ``jax.tree_util.Partial`` are leaves).
        input_matrix: Bbar, (n,) -> (n, s); a pytree likewise.
        C: (p, n) output matrix.
        E: (n, q) process-noise input map.
        D: (p, q) measurement-noise input map (the noise w of dimension q is shared; the
           paper's Remark 1 puts separate noises side by side: E = [E1 0], D = [0 D1]).
        state_names, input_names: labels used in tables and figures.
        name: a label for the system (design files record it).
    """

    drift: Callable
    input_matrix: Callable
    C: Float[Array, "p n"]
    E: Float[Array, "n q"]
    D: Float[Array, "p q"]
    state_names: tuple[str, ...] = eqx.field(static=True)
    input_names: tuple[str, ...] = eqx.field(static=True)
    name: str = eqx.field(static=True, default="system")

    def __init__(
        self,
        drift: Callable,
        input_matrix: Callable | None,
        C,
        E=None,
        D=None,
        *,
        n_inputs: int | None = None,
        state_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        name: str = "system",
    ):
        C = device_array(C)
        if C.ndim != 2:
            raise JaxobsError(f"C: expected a (p, n) matrix, got shape {C.shape}")
        p, n = C.shape
        if E is None and D is None:  # separate process and measurement noise (Remark 1)
            E = np.hstack([np.eye(n), np.zeros((n, p))])
            D = np.hstack([np.zeros((p, n)), np.eye(p)])
        elif E is None or D is None:
            raise JaxobsError("E, D: give both noise input maps or neither")
        E = device_array(E)
        D = device_array(D)
        if E.ndim == 1:
            E = E[:, None]
        if D.ndim == 1:
            D = D[:, None]
        if E.shape[0] != n:
            raise JaxobsError(f"E: expected {n} rows (the state dimension), got shape {E.shape}")
        if D.shape != (p, E.shape[1]):
            raise JaxobsError(f"D: expected shape ({p}, {E.shape[1]}), got {D.shape}")
        if input_matrix is None:
            n_inputs = 0 if n_inputs is None else n_inputs
            if n_inputs:
                raise JaxobsError("input_matrix: required when n_inputs > 0")

            def input_matrix(x):
                return jnp.zeros((n, 0), dtype=x.dtype)

        check_callable_shape("drift", drift, n, (n,))
        if n_inputs is not None:
            check_callable_shape("input_matrix", input_matrix, n, (n, n_inputs))
        self.drift = pytree_function(drift)
        self.input_matrix = pytree_function(input_matrix)
        self.C, self.E, self.D = C, E, D
        self.state_names = tuple(state_names or (f"x{i + 1}" for i in range(n)))
        if len(self.state_names) != n:
            raise JaxobsError(f"state_names: expected {n} names, got {len(self.state_names)}")
        if input_names is None:
            s = n_inputs
            if s is None:
                s = int(np.shape(input_matrix(jnp.zeros(n)))[1])
            input_names = tuple(f"u{i + 1}" for i in range(s))
        self.input_names = tuple(input_names)
        self.name = name

    def vector_field(self, x: Float[Array, " n"], u: Float[Array, " s"]) -> Float[Array, " n"]:
        """fbar(x) + Bbar(x) u; ``u`` may be empty for an autonomous system."""
        f = self.drift(x)
        if self.n_inputs == 0:
            return f
        return f + self.input_matrix(x) @ u

    @property
    def time(self) -> str:
        """A control-affine system is a continuous-time model (``systems.model`` protocol)."""
        return "continuous"

    def dynamics(self, x: Float[Array, " n"], u: Float[Array, " s"]) -> Float[Array, " n"]:
        """f(x, u) = fbar(x) + Bbar(x) u (the ``systems.model`` protocol's name)."""
        return self.vector_field(x, u)

    def output(self, x: Float[Array, " n"], u=None) -> Float[Array, " p"]:
        """y = C x (``u`` is accepted for the ``systems.model`` protocol and unused)."""
        return self.C @ x

    def with_noise_maps(self, E, D) -> ControlAffineSystem:
        """The same system with other noise input maps (E: (n, q), D: (p, q))."""
        return ControlAffineSystem(
            self.drift,
            self.input_matrix,
            self.C,
            E,
            D,
            n_inputs=self.n_inputs,
            state_names=self.state_names,
            input_names=self.input_names,
            name=self.name,
        )


class ParameterMatrix(eqx.Module):
    """A matrix that is multi-affine in parameters: M(p) = sum_k (prod_{i in monomial_k} p_i) M_k.

    Attributes:
        monomials: K tuples of distinct parameter indices; () is the constant term.
        terms: (K, r, c) coefficient matrices.
    """

    monomials: tuple[Monomial, ...] = eqx.field(static=True)
    terms: Float[Array, "K r c"]

    def __init__(self, monomials: Sequence[Sequence[int]], terms):
        mons = tuple(tuple(int(i) for i in m) for m in monomials)
        for m in mons:
            if len(set(m)) != len(m):
                raise JaxobsError(f"monomials: {m} repeats a parameter (not multi-affine)")
        terms = jnp.asarray(terms, dtype=jnp.float64)
        if terms.ndim != 3 or terms.shape[0] != len(mons):
            raise JaxobsError(
                f"terms: expected shape ({len(mons)}, rows, cols), got {tuple(terms.shape)}"
            )
        self.monomials = mons
        self.terms = terms

    @classmethod
    def from_dict(cls, shape: tuple[int, int], entries: dict[Monomial, np.ndarray]):
        """Build from {monomial: coefficient matrix}; missing shapes are checked."""
        mons = list(entries)
        terms = np.stack([np.broadcast_to(np.asarray(entries[m], float), shape) for m in mons])
        return cls(mons, terms)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.terms.shape[1:])

    def weights(self, params: Float[Array, "... P"]) -> Float[Array, "... K"]:
        """Monomial values at ``params`` (batched over leading axes)."""
        params = jnp.asarray(params)
        cols = []
        for m in self.monomials:
            w = jnp.ones(params.shape[:-1], dtype=params.dtype)
            for i in m:
                w = w * params[..., i]
            cols.append(w)
        return jnp.stack(cols, axis=-1)

    def __call__(self, params: Float[Array, "... P"]) -> Float[Array, "... r c"]:
        return jnp.tensordot(self.weights(params), self.terms, axes=1)

    def evaluate_numpy(self, params: np.ndarray) -> np.ndarray:
        """The same as ``__call__`` in numpy float64 (for the offline design and its check)."""
        params = np.asarray(params, dtype=float)
        w = np.stack(
            [np.prod(params[..., list(m)], axis=-1) if m else np.ones(params.shape[:-1])
             for m in self.monomials],
            axis=-1,
        )
        return np.tensordot(w, np.asarray(self.terms), axes=1)

    def depends_on(self) -> set[int]:
        """Indices of the parameters that appear with a nonzero coefficient."""
        t = np.asarray(self.terms)
        return {i for k, m in enumerate(self.monomials) if np.any(t[k] != 0) for i in m}


class NLPVEmbedding(eqx.Module):
    """x' = A(theta) x + G(theta) f(x) + B(theta) u with theta = scheduling(x).

    Attributes:
        system: the system that is embedded.
        theta_names: names of the n_theta scheduling parameters, in order.
        scheduling: theta(x), (n,) -> (n_theta,).
        scheduling_from_output: theta as a function of the measured output y, (p,) -> (n_theta,),
            when theta depends on measured states only (None otherwise).
        A, G, B: ParameterMatrix of shapes (n, n), (n, m), (n, s).
        nonlinearity: f(x), (n,) -> (m,).
        f_dependence: (m, n) bool, True where f_i depends on x_j (the LMI's
            f~' M f~ <= e' Gamma' M Gamma e needs each f_i to depend on one state when M is
            diagonal; the design checks this).
        gain_parameters: indices of the parameters the observer gain L(theta) is affine in.
    """

    system: ControlAffineSystem
    theta_names: tuple[str, ...] = eqx.field(static=True)
    scheduling: Callable = eqx.field(static=True)
    scheduling_from_output: Callable | None = eqx.field(static=True)
    A: ParameterMatrix
    G: ParameterMatrix
    B: ParameterMatrix
    nonlinearity: Callable = eqx.field(static=True)
    f_dependence: tuple[tuple[bool, ...], ...] = eqx.field(static=True)
    gain_parameters: tuple[int, ...] = eqx.field(static=True)

    def __init__(
        self,
        system: ControlAffineSystem,
        theta_names: Sequence[str],
        scheduling: Callable,
        A: ParameterMatrix,
        G: ParameterMatrix,
        B: ParameterMatrix,
        nonlinearity: Callable,
        f_dependence=None,
        *,
        scheduling_from_output: Callable | None = None,
        gain_parameters: Sequence[int] | None = None,
    ):
        n, s = system.n_states, system.n_inputs
        self.system = system
        self.theta_names = tuple(theta_names)
        n_theta = len(self.theta_names)
        m = int(np.shape(nonlinearity(jnp.zeros(n)))[0])
        for label, mat, shape in (("A", A, (n, n)), ("G", G, (n, m)), ("B", B, (n, s))):
            if mat.shape != shape:
                raise JaxobsError(f"{label}: expected shape {shape}, got {mat.shape}")
            bad = [i for mon in mat.monomials for i in mon if not 0 <= i < n_theta]
            if bad:
                raise JaxobsError(f"{label}: parameter index {bad[0]} outside 0..{n_theta - 1}")
        if f_dependence is None:  # read it off the Jacobian structure at random states
            import jax

            probe = np.random.default_rng(0).normal(size=(8, n))
            jac = np.stack([np.asarray(jax.jacfwd(nonlinearity)(jnp.asarray(z))) for z in probe])
            f_dependence = np.any(jac != 0, axis=0)
        dep = np.asarray(f_dependence, dtype=bool)
        if dep.shape != (m, n):
            raise JaxobsError(f"f_dependence: expected shape ({m}, {n}), got {dep.shape}")
        self.f_dependence = tuple(tuple(bool(v) for v in row) for row in dep)
        self.scheduling = scheduling
        self.scheduling_from_output = scheduling_from_output
        self.A, self.G, self.B = A, G, B
        self.nonlinearity = nonlinearity
        self.gain_parameters = tuple(range(n_theta) if gain_parameters is None else gain_parameters)

    @property
    def n_theta(self) -> int:
        return len(self.theta_names)

    @property
    def n_nonlinear(self) -> int:
        return len(self.f_dependence)

    def vector_field(self, x: Float[Array, " n"], u: Float[Array, " s"]) -> Float[Array, " n"]:
        """A(theta(x)) x + G(theta(x)) f(x) + B(theta(x)) u."""
        theta = self.scheduling(x)
        out = self.A(theta) @ x + self.G(theta) @ self.nonlinearity(x)
        if self.system.n_inputs:
            out = out + self.B(theta) @ u
        return out


class QuasiLPVEmbedding(eqx.Module):
    """x' = A(rho) x + B(rho) u with rho = scheduling(x); A, B affine or multi-affine in rho."""

    system: ControlAffineSystem
    rho_names: tuple[str, ...] = eqx.field(static=True)
    scheduling: Callable = eqx.field(static=True)
    A: ParameterMatrix
    B: ParameterMatrix

    def __init__(self, system, rho_names, scheduling, A, B):
        n, s = system.n_states, system.n_inputs
        if A.shape != (n, n):
            raise JaxobsError(f"A: expected shape {(n, n)}, got {A.shape}")
        if B.shape != (n, s):
            raise JaxobsError(f"B: expected shape {(n, s)}, got {B.shape}")
        self.system = system
        self.rho_names = tuple(rho_names)
        self.scheduling = scheduling
        self.A, self.B = A, B

    @property
    def n_rho(self) -> int:
        return len(self.rho_names)

    def vector_field(self, x, u):
        rho = self.scheduling(x)
        out = self.A(rho) @ x
        if self.system.n_inputs:
            out = out + self.B(rho) @ u
        return out


def control_affine_system_of(embedding, needs: str) -> ControlAffineSystem:
    """``embedding.system``, or a one-line ``JaxobsError`` (naming ``embedding`` and what ``needs``
    it) when it is not a ``ControlAffineSystem`` (the NLPV observer and the LMI designs use its
    drift and input matrix)."""
    sys = embedding.system
    if not isinstance(sys, ControlAffineSystem):
        raise JaxobsError(f"embedding: {needs} needs a control-affine system "
                          f"(ControlAffineSystem), got a {type(sys).__name__}")
    return sys


def check_callable_shape(name: str, fn: Callable, n: int, expected: tuple[int, ...]) -> None:
    """Raise ``JaxobsError`` unless ``fn`` maps an (n,) state to an array of ``expected`` shape
    (checked abstractly with ``jax.eval_shape``: nothing is computed)."""
    import jax

    try:
        out = jax.eval_shape(fn, jax.ShapeDtypeStruct((n,), jnp.float64))
    except Exception as exc:  # a user's function: say which one failed and how
        msg = f"{type(exc).__name__}: {exc}".splitlines()[0]
        raise JaxobsError(f"{name}: calling it on a ({n},) state failed: {msg}") from None
    shape = tuple(getattr(out, "shape", ()))
    if shape != expected:
        raise JaxobsError(f"{name}: expected it to return shape {expected} for a ({n},) state, "
                          f"got {shape}")
