"""Theorem 1 of the paper (the NLPV observer LMI), its gain-bounded variant, and the trade-off.

Observer x^' = A(theta) x^ + G(theta) f(x^) + B(theta) u + L(theta)(y - C x^) with
L(theta) = L0 + sum_j theta_{g_j} L_j and R_j = P L_j. Theorem 1 as printed: find P > 0,
diagonal M > 0, R_j and mu > 0 minimizing mu subject to, at every vertex theta of the box,

    [ Sigma_1     P E - R(theta) D   P G(theta) ]
    [   *            -mu I_q             0      ]  <=  0,
    [   *               *               -M      ]

    Sigma_1 = He(P A(theta)) - He(R(theta) C) + Gamma' M Gamma + sigma P,   He(X) = X + X'.

It certifies V' + sigma V - mu |w|^2 <= 0 for V = e' P e, i.e. ||e||^2_L2 <= (V(0) + mu
||w||^2_L2) / (sigma lambda_min(P)). Every block is affine in (P, M, R, mu) and multi-affine in
theta (see ``polytope``), so the vertices cover the box.

Two facts decide what "as printed" returns (numbers in the report of ``jaxobs design --table1``):
- The LMI is homogeneous in (P, M, R, mu): scaling all four by t > 0 keeps it feasible, so
  min mu over P > 0 has infimum 0 and the reported mu only means something relative to the
  strictness margin chosen for P > 0 (here P >= p_min I, M >= m_min I, p_min = m_min = 1e-6).
  The scale-free figure is mu / (sigma lambda_min(P)) (``l2_gain_bound`` below is its root).
- With one shared noise (E = 1_4, D = 1_2) the term P(E - L D) vanishes when L0 D = E and
  L_j D = 0; min mu pushes towards that cancellation, with gains of order 1e4-1e5.

Gain-bounded variant (the practical one): P >= I and, for each column r of each R_j,
[[K^2, r'], [r, P]] >= 0, i.e. r' P^-1 r <= K^2. Then every entry of every L_j is at most K:
|L_j[i, k]| = |e_i' P^-1 r_k| <= sqrt(e_i' P^-1 e_i) sqrt(r_k' P^-1 r_k) <= 1 * K
(Cauchy-Schwarz in the P^-1 inner product, and P >= I gives (P^-1)_ii <= 1). This is tighter
than ||R_j||_2 <= K (``gain_norm="spectral"``, where |L_ik| <= ||L_j||_2 <= ||P^-1|| ||R_j||_2
<= K), because r' P^-1 r <= |r|^2 <= ||R_j||_2^2.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import cvxpy as cp
import numpy as np

from jaxobs._validation import JaxobsError, check_positive, check_shape
from jaxobs.design.constants import DEFAULT_SIGMA
from jaxobs.design.infeasibility import LMIData, prove_infeasible
from jaxobs.design.io import Design
from jaxobs.design.polytope import (
    bounds_dict,
    box_from_bounds,
    check_single_state_dependence,
    vertices,
)
from jaxobs.systems.base import control_affine_system_of

#: Strictness margins of Theorem 1 "as printed" (P > 0, M > 0 as P >= p_min I, M >= m_min I).
PRINTED_P_MIN = 1e-6
PRINTED_M_MIN = 1e-6
GAIN_NORMS = ("column", "spectral")
OK_STATUSES = ("optimal", "optimal_inaccurate")
#: Statuses of a returned design: the two above, or "bisection" (see ``solve_vertex_lmi``).


class InfeasibleDesign(JaxobsError):
    """The LMI has no solution the solver could return.

    ``status`` is "infeasible" only with a checked certificate of infeasibility (``evidence``,
    the report of ``certificate.check_infeasibility``); otherwise "solver_error (...)" says what
    the solver returned and why no certificate was found.
    Attributes: method, status, hint (what to loosen), seconds (time spent), evidence.
    """

    def __init__(self, method: str, status: str, hint: str, seconds: float = float("nan"),
                 evidence: dict | None = None):
        self.method, self.status, self.hint, self.seconds = method, status, hint, seconds
        self.evidence = evidence
        why = f" ({evidence['reason']})" if evidence and evidence.get("verified") else ""
        super().__init__(f"{method}: no observer: solver status {status!r}{why}; {hint}")


class LMISolution(NamedTuple):
    """Raw solver output: P (n, n), M (m, m), R tuple of (n, p), mu, status and timings.

    ``fallback`` is None for a direct solve, else a dict describing the mu bisection."""

    status: str
    P: np.ndarray
    M: np.ndarray
    R: tuple[np.ndarray, ...]
    mu: float
    build_seconds: float
    solver_seconds: float
    iterations: int
    fallback: dict | None = None


def _batch_const(value: np.ndarray, count: int):
    """A constant (r, c) matrix repeated along a leading axis: (count, r, c)."""
    return np.broadcast_to(value, (count, *value.shape)).copy()


def _tile(expr, count: int):
    """An (r, c) cvxpy expression repeated along a leading axis: (count, r, c)."""
    r, c = expr.shape
    return cp.multiply(np.ones((count, r, c)), cp.reshape(expr, (1, r, c), order="C"))


def _batched_gain(R, W: np.ndarray):
    """R(theta_v) = sum_j W[v, j] R_j for every vertex: (J+1, n, p) variable -> (V, n, p)."""
    J1, n, p = R.shape
    flat = cp.reshape(R, (J1, n * p), order="C").T @ W.T  # (n p, V)
    return cp.permute_dims(cp.reshape(flat, (n, p, W.shape[0]), order="C"), (2, 0, 1))


class _Model(NamedTuple):
    problem: cp.Problem
    P: cp.Variable
    M: cp.Variable | None
    R: cp.Variable
    mu: cp.Variable | cp.Parameter
    block: cp.Expression


def _build(F, W, C, E, D, sigma, G, gamma, gain_bound, gain_norm, p_min, m_min,
           fixed_mu: bool) -> _Model:
    """The vertex LMI as one batched PSD constraint; mu a variable (minimized) or a parameter
    (a feasibility problem for the bisection fallback)."""
    V, n, _ = F.shape
    p, q = C.shape[0], E.shape[1]
    J1 = W.shape[1]
    P = cp.Variable((n, n), symmetric=True, name="P")
    R = cp.Variable((J1, n, p), name="R")
    mu = cp.Parameter(nonneg=True, name="mu") if fixed_mu else cp.Variable(name="mu")
    Rv = _batched_gain(R, W)
    X = P @ F - Rv @ _batch_const(C, V)  # (V, n, n)
    S = sigma * P
    cons = [P >> p_min * np.eye(n)] + ([] if fixed_mu else [mu >= 0])
    m = 0 if G is None else G.shape[2]
    mvec = None
    if m:
        mvec = cp.Variable(m, name="M")
        S = S + gamma.T @ cp.diag(mvec) @ gamma
        cons.append(mvec >= m_min)
    Y = P @ _batch_const(E, V) - Rv @ _batch_const(D, V)  # (V, n, q)
    top = [X + cp.permute_dims(X, (0, 2, 1)) + _tile(S, V), Y]
    mid = [cp.permute_dims(Y, (0, 2, 1)),
           -cp.multiply(_batch_const(np.eye(q), V), cp.reshape(mu, (1, 1, 1), order="C"))]
    rows = [top, mid]
    if m:
        PG = P @ G  # (V, n, m)
        top.append(PG)
        mid.append(np.zeros((V, q, m)))
        rows.append([cp.permute_dims(PG, (0, 2, 1)), np.zeros((V, m, q)),
                     -_tile(cp.diag(mvec), V)])
    block = cp.concatenate([cp.concatenate(r, axis=2) for r in rows], axis=1)
    cons.append(cp.PSD(-block))
    if gain_bound is not None:
        k = float(gain_bound)
        for j in range(J1):
            Rj = R[j]
            if gain_norm == "column":
                for c in range(p):
                    col = cp.reshape(Rj[:, c], (n, 1), order="C")
                    cons.append(cp.bmat([[np.array([[k**2 * p_min]]), col.T], [col, P]]) >> 0)
            else:
                cons.append(cp.bmat([[k * p_min * np.eye(p), Rj.T],
                                     [Rj, k * p_min * np.eye(n)]]) >> 0)
    objective = cp.Minimize(0) if fixed_mu else cp.Minimize(mu)
    return _Model(cp.Problem(objective, cons), P, mvec, R, mu, block)


def _run(model: _Model, solver_options) -> str:
    """Solve with Clarabel; the cvxpy status, or "solver_error"."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # cvxpy's notes on N-d expressions / inaccuracy
            model.problem.solve(solver=cp.CLARABEL, canon_backend=cp.SCIPY_CANON_BACKEND,
                                **dict(solver_options or {}))
        return str(model.problem.status)
    except cp.error.SolverError:
        return "solver_error"


def _accept(model: _Model, status: str, tol: float = 1e-7) -> bool:
    """A returned point counts when its blocks are <= tol * scale (checked again, fully and
    independently, by the certificate)."""
    if status not in OK_STATUSES or model.P.value is None:
        return False
    eig = np.linalg.eigvalsh(-np.asarray(model.block.value))
    return bool(np.all(eig[:, 0] >= -tol * np.abs(eig).max(axis=1)))


def _values(model: _Model, mu: float):
    P = 0.5 * (model.P.value + model.P.value.T)
    M = np.diag(model.M.value) if model.M is not None else np.zeros((0, 0))
    return P, M, tuple(np.array(model.R.value[j]) for j in range(model.R.shape[0])), mu


def _bisect_mu(args, solver_options, *, rel_tol: float = 0.02, max_solves: int = 40):
    """min mu by feasibility problems in mu (geometric bisection); None when none is feasible.

    Used only when the direct solve fails: Clarabel's NumericalError near the optimum of the
    ill-conditioned problems between the gain-bounded and the cancelling regimes, or its
    "infeasible_inaccurate" on badly scaled but feasible ones (separate noises, mu ~ 1e7).
    """
    model = _build(*args, fixed_mu=True)
    p_min = args[10]
    solves, best, lo = 0, None, 0.0
    for k in range(-8, 13):  # bracket: the first feasible mu on a decade grid
        model.mu.value = p_min * 10.0**k
        solves += 1
        if _accept(model, _run(model, solver_options)):
            best = _values(model, model.mu.value)
            break
        lo = model.mu.value
    if best is None:
        return None, {"solves": solves}
    hi = best[3]
    while solves < max_solves and (lo == 0.0 or hi / lo > 1 + rel_tol):
        mid = np.sqrt(lo * hi) if lo > 0 else hi / 10.0
        model.mu.value = mid
        solves += 1
        if _accept(model, _run(model, solver_options)):
            best, hi = _values(model, mid), mid
        else:
            lo = mid
        if lo == 0.0 and hi < p_min * 1e-12:
            break
    return best, {"solves": solves, "mu_interval": [lo, hi], "rel_tol": rel_tol}


def solve_vertex_lmi(
    F: np.ndarray,
    W: np.ndarray,
    C: np.ndarray,
    E: np.ndarray,
    D: np.ndarray,
    *,
    sigma: float,
    G: np.ndarray | None = None,
    gamma: np.ndarray | None = None,
    gain_bound: float | None = None,
    gain_norm: str = "column",
    p_min: float = PRINTED_P_MIN,
    m_min: float = PRINTED_M_MIN,
    method: str = "lmi",
    solver_options: Mapping[str, Any] | None = None,
    fallback: bool = True,
) -> LMISolution:
    """Minimize mu subject to the observer LMI at V points, solved with Clarabel.

    Block at point v (the G column and M row only when G is given):

        [[He(P F_v - R_v C) + sigma P (+ Gamma' M Gamma), P E - R_v D, P G_v],
         [*, -mu I_q, 0], [*, *, -M]] <= 0,       R_v = sum_j W[v, j] R_j.

    Args: F (V, n, n), W (V, J+1), C (p, n), E (n, q), D (p, q), G (V, n, m), gamma (m, n).
    gain_bound K with gain_norm "column" (r' P^-1 r <= K^2 p_min per column of R_j) or
    "spectral" (||R_j||_2 <= K p_min); either gives |L_j entries| <= K since P >= p_min I.
    When Clarabel returns no solution, a certificate of infeasibility is searched and checked
    (``infeasibility``); without one, and with ``fallback`` set, mu is found by a bisection of
    feasibility problems instead (status "bisection", details in ``fallback``).
    Raises ``InfeasibleDesign`` when no solution comes back: status "infeasible" with a checked
    certificate (``evidence``), else "solver_error (...)" saying why.
    """
    t0 = time.perf_counter()
    args = (F, W, C, E, D, sigma, G, gamma, gain_bound, gain_norm, p_min, m_min)
    model = _build(*args, fixed_mu=False)
    t1 = time.perf_counter()
    status = _run(model, solver_options)
    if status in OK_STATUSES and model.P.value is not None and model.mu.value is not None:
        stats = model.problem.solver_stats
        P, M, R, mu = _values(model, float(model.mu.value))
        return LMISolution(status, P, M, R, mu, t1 - t0, time.perf_counter() - t1,
                           int(stats.num_iters or 0) if stats is not None else 0)
    hint = _hint(sigma, gain_bound)
    evidence = prove_infeasible(LMIData(F, W, C, G, gamma, sigma, gain_bound, gain_norm, p_min,
                                        m_min), solver_options)
    evidence["solver_status"] = status
    if evidence["verified"]:
        raise InfeasibleDesign(method, "infeasible", hint, time.perf_counter() - t0, evidence)
    if status in ("solver_error", "infeasible_inaccurate", "infeasible") and fallback:
        best, info = _bisect_mu(args, solver_options)
        if best is not None:
            info["first_status"] = status
            return LMISolution("bisection", *best, t1 - t0, time.perf_counter() - t1,
                               0, info)
        status = (f"solver_error (solver status {status!r}, bisection found no feasible mu, "
                  f"no infeasibility certificate: {evidence['reason']})")
    else:
        status = f"solver_error (solver status {status!r}, no infeasibility certificate: " \
                 f"{evidence['reason']})"
    raise InfeasibleDesign(method, status, hint, time.perf_counter() - t0, evidence)


def _hint(sigma: float, gain_bound: float | None) -> str:
    parts = [f"loosen: lower --sigma (now {sigma:g})"]
    if gain_bound is not None:
        parts.append(f"raise or drop --gain-bound (now {gain_bound:g})")
    parts.append("or narrow the parameter/state bounds (--bounds)")
    return ", ".join(parts)


def gains_from(P: np.ndarray, R: Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
    """L_j = P^-1 R_j."""
    return tuple(np.linalg.solve(P, Rj) for Rj in R)


def as_box(bounds, names: Sequence[str], what: str) -> np.ndarray:
    """A (k, 2) box from {name: [lo, hi]} or an array (k, 2)."""
    if isinstance(bounds, Mapping):
        return box_from_bounds(bounds, names, what)
    box = np.asarray(bounds, dtype=float)
    check_shape(what, box, (len(names), 2))
    if np.any(box[:, 0] > box[:, 1]) or not np.all(np.isfinite(box)):
        raise JaxobsError(f"{what}: expected finite [lo, hi] rows with lo <= hi")
    return box


def noise_maps(system, E, D) -> tuple[np.ndarray, np.ndarray]:
    """E (n, q), D (p, q) as given, or the system's own."""
    E = np.asarray(system.E if E is None else E, dtype=float)
    D = np.asarray(system.D if D is None else D, dtype=float)
    E = E[:, None] if E.ndim == 1 else E
    D = D[:, None] if D.ndim == 1 else D
    check_shape("E", E, (system.n_states, None))
    check_shape("D", D, (system.n_outputs, E.shape[1]))
    return E, D


def formulation(gain_bound, gain_norm: str,
                p_min: float | None = None) -> tuple[float, float, dict[str, Any]]:
    """(p_min, m_min, synthesis notes) for the printed problem or the gain-bounded one.

    p_min defaults to 1e-6 (as printed) without a gain bound and to 1 (P >= I) with one.
    """
    if gain_norm not in GAIN_NORMS:
        raise JaxobsError(f"gain_norm: expected one of {GAIN_NORMS}, got {gain_norm!r}")
    if gain_bound is None:
        p_min = PRINTED_P_MIN if p_min is None else check_positive("p_min", p_min)
        label = "as printed" if p_min == PRINTED_P_MIN else f"P >= {p_min:g} I"
        return p_min, PRINTED_M_MIN, {
            "formulation": f"{label} (P >= p_min I, M >= m_min I, no gain bound)"}
    check_positive("gain_bound", gain_bound)
    p_min = 1.0 if p_min is None else check_positive("p_min", p_min)
    proof = ("P >= p I and r'P^-1 r <= K^2 p per column r of R_j: |L_ik| <= "
             "sqrt((P^-1)_ii) sqrt(r_k'P^-1 r_k) <= K" if gain_norm == "column" else
             "P >= p I and ||R_j||_2 <= K p: |L_ik| <= ||L_j||_2 <= ||P^-1||_2 ||R_j||_2 <= K")
    return p_min, PRINTED_M_MIN, {"formulation": f"gain-bounded ({gain_norm})",
                                  "gain_bound_proof": proof}


def finish_design(
    method: str, sol: LMISolution, *, sigma: float, theta_names, theta_box, gain_parameters,
    gamma, E, D, C, gain_bound, system_name: str, synthesis: dict[str, Any], notes: str,
) -> Design:
    """Wrap a solution as a ``Design`` (unverified; the certificate check sets ``verified``)."""
    L = gains_from(sol.P, sol.R)
    lam = float(np.linalg.eigvalsh(sol.P)[0])
    synthesis = dict(synthesis)
    synthesis.update(
        solver="CLARABEL (cvxpy)", build_seconds=sol.build_seconds,
        solver_seconds=sol.solver_seconds, iterations=sol.iterations, fallback=sol.fallback,
        lambda_min_P=lam, lambda_max_P=float(np.linalg.eigvalsh(sol.P)[-1]),
        l2_gain_bound=float(np.sqrt(max(sol.mu, 0.0) / (sigma * lam))) if lam > 0 else None,
        L0D=(L[0] @ D).tolist(),
        cancellation_residual=float(np.linalg.norm(E - L[0] @ D) / max(np.linalg.norm(E), 1e-300)),
    )
    l2 = synthesis["l2_gain_bound"]
    head = (f"{method}, {synthesis['formulation']}, sigma = {sigma:g}: status {sol.status}, "
            f"mu = {sol.mu:.3g} (sqrt {np.sqrt(max(sol.mu, 0.0)):.3g}), largest gain "
            f"{max(float(np.abs(Lj).max()) for Lj in L):.3g}, |E - L0 D|/|E| = "
            f"{synthesis['cancellation_residual']:.2g}, L2 bound sqrt(mu/(sigma "
            f"lambda_min P)) = {'n/a' if l2 is None else format(l2, '.3g')}.")
    notes = head + (" " + notes if notes else "")
    return Design(
        method=method, status=sol.status, feasible=True, verified=False, mu=sol.mu,
        sigma=float(sigma), theta_names=tuple(theta_names),
        theta_bounds=bounds_dict(theta_box, theta_names),
        gain_parameters=tuple(theta_names[i] for i in gain_parameters),
        gamma=np.asarray(gamma, dtype=float), E=E, D=D, C=np.asarray(C, dtype=float),
        P=sol.P, M=sol.M, R=sol.R, L=L, max_vertex_eig=float("nan"),
        solve_seconds=sol.build_seconds + sol.solver_seconds, system=system_name,
        gain_bound=None if gain_bound is None else float(gain_bound),
        synthesis=synthesis, notes=notes,
    )


def attach_certificate(design: Design, embedding, *, trajectory=None, n_random: int = 10_000,
                       check: bool = True) -> Design:
    """Absorb the solver's excess (``certificate.absorb_excess``), run the independent strict
    check and record it (``verified``, ``checks``, ``max_vertex_eig``)."""
    if not check:
        return design
    from jaxobs.design.certificate import absorb_excess, check_certificate

    design = absorb_excess(design, embedding)
    report = check_certificate(design, embedding, trajectory=trajectory, n_random=n_random)
    return design.replace(verified=bool(report["verified"]), checks=report,
                          max_vertex_eig=float(report["vertices"]["max_eig"]))


def design_nlpv(
    embedding,
    theta_bounds,
    gamma,
    *,
    sigma: float = DEFAULT_SIGMA,
    gain_bound: float | None = None,
    gain_norm: str = "column",
    E=None,
    D=None,
    trajectory=None,
    n_random: int = 10_000,
    check: bool = True,
    p_min: float | None = None,
    notes: str = "",
    synthesis: Mapping[str, Any] | None = None,
    solver_options: Mapping[str, Any] | None = None,
) -> Design:
    """Theorem 1 (``gain_bound=None``: as printed) or its gain-bounded variant -> ``Design``.

    Args:
        embedding: an ``NLPVEmbedding`` (A, G multi-affine in theta; L affine in
            ``embedding.gain_parameters``); each f_i must depend on one state.
        theta_bounds: {name: [lo, hi]} for every theta name, or a (n_theta, 2) array.
        gamma: (m, n) Jacobian bound Gamma of f (``polytope.gamma_from_jacobian_bounds``).
        sigma: decay rate; gain_bound: K, every |L_j entry| <= K (P >= I, see module doc).
        E, D: noise maps (n, q), (p, q); default the embedding's system's.
        trajectory: states (N, n) or (S, N, n) for the certificate's trajectory check.
        p_min: P >= p_min I (default 1e-6 as printed, 1 with a gain bound).
    Returns a ``Design`` with method "nlpv"; ``verified`` from ``check_certificate``.
    Raises ``InfeasibleDesign`` when the solver returns no solution.
    """
    check_positive("sigma", sigma)
    check_single_state_dependence(embedding.f_dependence)
    sys = control_affine_system_of(embedding, "the NLPV LMI design")
    names = embedding.theta_names
    box = as_box(theta_bounds, names, "theta_bounds")
    m, n = embedding.n_nonlinear, sys.n_states
    gamma = np.asarray(gamma, dtype=float)
    check_shape("gamma", gamma, (m, n))
    if np.any(gamma < 0) or not np.all(np.isfinite(gamma)):
        raise JaxobsError("gamma: expected finite non-negative entries (bounds of |df_i/dx_j|)")
    E, D = noise_maps(sys, E, D)
    C = np.asarray(sys.C, dtype=float)
    verts = vertices(box)
    gidx = list(embedding.gain_parameters)
    W = np.hstack([np.ones((len(verts), 1)), verts[:, gidx]])
    p_min, m_min, extra = formulation(gain_bound, gain_norm, p_min)
    sol = solve_vertex_lmi(
        embedding.A.evaluate_numpy(verts), W, C, E, D, sigma=sigma,
        G=embedding.G.evaluate_numpy(verts), gamma=gamma, gain_bound=gain_bound,
        gain_norm=gain_norm, p_min=p_min, m_min=m_min, method="nlpv (Theorem 1)",
        solver_options=solver_options,
    )
    extra.update(p_min=p_min, m_min=m_min, n_vertices=len(verts), gain_norm=gain_norm,
                 **dict(synthesis or {}))
    design = finish_design(
        "nlpv", sol, sigma=sigma, theta_names=names, theta_box=box, gain_parameters=gidx,
        gamma=gamma, E=E, D=D, C=C, gain_bound=gain_bound, system_name=sys.name,
        synthesis=extra, notes=notes,
    )
    return attach_certificate(design, embedding, trajectory=trajectory, n_random=n_random,
                              check=check)


#: Gain bounds of the default trade-off sweep (None: no bound).
DEFAULT_SWEEP = (2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1e3, 1e4, None)


class TradeoffPoint(NamedTuple):
    """One point of the mu-vs-gain curve (design is None when infeasible)."""

    gain_bound: float | None
    status: str
    feasible: bool
    verified: bool
    mu: float
    max_gain: float
    solve_seconds: float
    design: Design | None
    #: For an infeasible point: the certificate check's report (``InfeasibleDesign.evidence``).
    evidence: dict | None = None


def gain_tradeoff(
    embedding,
    theta_bounds,
    gamma,
    *,
    gain_bounds: Sequence[float | None] = DEFAULT_SWEEP,
    design_fn=None,
    **kwargs,
) -> list[TradeoffPoint]:
    """Solve for each gain bound K and return the mu-vs-largest-gain curve.

    Every point has P >= I (so mu is comparable along the curve); K = None is the unbounded
    end (Theorem 1 with P >= I instead of P >= 1e-6 I: the same gains, mu scaled).
    ``design_fn`` defaults to ``design_nlpv`` (``design_dmvt`` works alike, with Jacobian
    bounds in place of gamma); other keyword arguments pass through (sigma, E, D, trajectory,
    gain_norm, n_random, ...). Infeasible points are kept, with their status.
    """
    design_fn = design_fn or design_nlpv
    kwargs.setdefault("p_min", 1.0)
    out = []
    for k in gain_bounds:
        t0 = time.perf_counter()
        try:
            d = design_fn(embedding, theta_bounds, gamma, gain_bound=k, **kwargs)
        except InfeasibleDesign as exc:
            out.append(TradeoffPoint(k, exc.status, False, False, float("nan"), float("nan"),
                                     time.perf_counter() - t0, None, exc.evidence))
            continue
        out.append(TradeoffPoint(k, d.status, True, d.verified, d.mu, d.max_gain,
                                 d.solve_seconds, d))
    return out
