"""An H2 (error-covariance) variant of Theorem 1: the gains that minimize a bound on the
steady-state mean square error under white noise, in the same vertex-LMI framework.

Theorem 1 bounds the L2 gain from w to e (a worst case); under white noise the mean square error
is what the estimate is judged by. With the observer error e' = (A(theta) - L(theta) C) e +
G(theta) (f(x) - f(x^)) + (E - L(theta) D) S w, S = diag(noise_weights) (the noise channels'
standard deviations, unit-intensity w), V = e' P e and the same Young bound as Theorem 1
((f(x) - f(x^))' M (f(x) - f(x^)) <= e' Gamma' M Gamma e), Ito's rule gives

    d E[V] / dt <= -E[e' Qz e] + trace(S (E - L D)' P (E - L D) S)

whenever, at every vertex theta of the box (the blocks are multi-affine in theta),

    [[He(P A - R C) + Gamma' M Gamma + sigma P + Qz, P G], [*, -M]] <= 0,          (block 1)
    [[W, S (P E - R D)'], [(P E - R D) S, P]] >= 0                                  (block 2)

(R = P L). Then the stationary E[e' Qz e] <= trace(W) (and V decays at rate sigma without noise).
Minimizing trace(W) over P > 0, diagonal M > 0, R_j, W is a convex SDP (Clarabel). Qz =
diag(error_weight) weights the error states. The DMVT treatment of the nonlinearity (F = A + G H
at the vertices of the Jacobian box, no M) is the same with G = None.

The certificate (``certificate.check_certificate``, method "nlpv-h2" / "dmvt-h2") rebuilds both
blocks from the saved P, M, L, W at vertices, random points and a trajectory.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from typing import Any

import cvxpy as cp
import numpy as np

from jaxobs._validation import JaxobsError, check_shape
from jaxobs.design.io import Design
from jaxobs.design.nlpv_lmi import as_box, attach_certificate, gains_from, noise_maps
from jaxobs.design.polytope import (
    bounds_dict,
    check_single_state_dependence,
    jacobian_vertices,
    vertices,
)
from jaxobs.systems.base import control_affine_system_of

#: Strictness margins (P >= P_MIN I, M >= M_MIN I); the objective fixes the scale, so these
#: only keep the solver off the boundary.
P_MIN = 1e-6
M_MIN = 1e-6


def noise_intensity_weights(scenario) -> np.ndarray:
    """Standard deviations (q,) of the scenario's noise channels as continuous white noise.

    "paper" convention: w_k ~ N(0, Sigma) on the state derivative per sample, v_k ~ N(0, Sigma)
    per sample: both are white noise of intensity Sigma dt; "sde": intensity Sigma.
    """
    cov = np.asarray(scenario.noise_cov, dtype=float)
    scale = scenario.dt if scenario.noise == "paper" else 1.0
    return np.sqrt(np.diag(cov) * scale)


def h2_blocks(design: Design, F: np.ndarray, G: np.ndarray | None, theta: np.ndarray):
    """Blocks 1 (N, n+m, n+m) (<= 0 required) and 2 (N, q+n, q+n) (>= 0 required) at points
    theta (N, k) with model matrices F (N, n, n), G (N, n, m) or None. Uses R = P L(theta)."""
    syn = design.synthesis
    P, M, C = design.P, design.M, design.C
    n = P.shape[0]
    Qz = np.diag(np.asarray(syn["error_weight"], dtype=float))
    S = np.diag(np.asarray(syn["noise_weights"], dtype=float))
    W = np.asarray(syn["W"], dtype=float)
    theta = np.atleast_2d(theta)
    gidx = list(design.gain_indices())
    L = np.broadcast_to(design.L[0], (len(theta), *design.L[0].shape))
    if gidx:
        L = L + np.einsum("nj,jab->nab", theta[:, gidx], np.stack(design.L[1:]))
    R = P @ L
    PF = P @ F - R @ C
    top = PF + np.swapaxes(PF, 1, 2) + design.sigma * P + Qz
    m = 0 if G is None else G.shape[2]
    b1 = np.zeros((len(theta), n + m, n + m))
    b1[:, :n, :n] = top + (design.gamma.T @ M @ design.gamma if m else 0.0)
    if m:
        PG = P @ G
        b1[:, :n, n:] = PG
        b1[:, n:, :n] = np.swapaxes(PG, 1, 2)
        b1[:, n:, n:] = -M
    Y = (P @ design.E - R @ design.D) @ S  # (N, n, q)
    q = Y.shape[2]
    b2 = np.zeros((len(theta), q + n, q + n))
    b2[:, :q, :q] = W
    b2[:, :q, q:] = np.swapaxes(Y, 1, 2)
    b2[:, q:, :q] = Y
    b2[:, q:, q:] = P
    sym = lambda b: 0.5 * (b + np.swapaxes(b, 1, 2))  # noqa: E731
    return sym(b1), sym(b2)


def solve_h2_lmi(F, Wt, C, E, D, *, sigma: float, G=None, gamma=None, error_weight=None,
                 noise_weights=None, solver_options: Mapping[str, Any] | None = None):
    """min trace(W) subject to blocks 1 and 2 (module docstring) at V points.

    F (V, n, n), Wt (V, J+1) (R_v = sum_j Wt[v, j] R_j), C (p, n), E (n, q), D (p, q),
    G (V, n, m) and gamma (m, n) or None. Returns (status, P, M, R tuple, W, seconds).
    """
    V, n, _ = F.shape
    p, q = C.shape[0], E.shape[1]
    J1 = Wt.shape[1]
    Qz = np.diag(np.ones(n) if error_weight is None else np.asarray(error_weight, float))
    S = np.diag(np.ones(q) if noise_weights is None else np.asarray(noise_weights, float))
    P = cp.Variable((n, n), symmetric=True)
    R = [cp.Variable((n, p)) for _ in range(J1)]
    W = cp.Variable((q, q), symmetric=True)
    m = 0 if G is None else G.shape[2]
    mvec = cp.Variable(m) if m else None
    cons = [P >> P_MIN * np.eye(n)] + ([mvec >= M_MIN] if m else [])
    for v in range(V):
        Rv = sum(Wt[v, j] * R[j] for j in range(J1))
        X = P @ F[v] - Rv @ C
        top = X + X.T + sigma * P + Qz
        if m:
            top = top + gamma.T @ cp.diag(mvec) @ gamma
            PG = P @ G[v]
            b1 = cp.bmat([[top, PG], [PG.T, -cp.diag(mvec)]])
        else:
            b1 = top
        cons.append(0.5 * (b1 + b1.T) << 0)
        Y = (P @ E - Rv @ D) @ S
        b2 = cp.bmat([[W, Y.T], [Y, P]])
        cons.append(0.5 * (b2 + b2.T) >> 0)
    prob = cp.Problem(cp.Minimize(cp.trace(W)), cons)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL, **dict(solver_options or {}))
        status = str(prob.status)
    except cp.error.SolverError:
        status = "solver_error"
    seconds = time.perf_counter() - t0
    if status not in ("optimal", "optimal_inaccurate") or P.value is None:
        from jaxobs.design.nlpv_lmi import InfeasibleDesign

        raise InfeasibleDesign("h2", status, "lower --sigma or narrow the bounds", seconds)
    Pv = 0.5 * (P.value + P.value.T)
    Mv = np.diag(mvec.value) if m else np.zeros((0, 0))
    return status, Pv, Mv, tuple(np.array(r.value) for r in R), 0.5 * (W.value + W.value.T), \
        seconds


def design_h2(
    embedding,
    theta_bounds,
    gamma=None,
    *,
    treatment: str = "young",
    jacobian_bounds=None,
    sigma: float = 0.0,
    error_weight=None,
    noise_weights=None,
    E=None,
    D=None,
    trajectory=None,
    n_random: int = 10_000,
    check: bool = True,
    notes: str = "",
    synthesis: Mapping[str, Any] | None = None,
    solver_options: Mapping[str, Any] | None = None,
) -> Design:
    """The H2 observer design (module docstring) -> ``Design`` "nlpv-h2" or "dmvt-h2".

    treatment "young": Theorem 1's Gamma / M bound of the nonlinearity (needs gamma (m, n));
    "dmvt": the Jacobian box (needs jacobian_bounds (lower, upper)). error_weight (n,),
    noise_weights (q,) (standard deviations; ``noise_intensity_weights``), default ones;
    sigma >= 0 a decay rate kept in block 1; trajectory: states, or (states, measurements) to
    check theta(y). Other arguments as ``design_nlpv``.
    """
    if treatment not in ("young", "dmvt"):
        raise JaxobsError(f"treatment: expected 'young' or 'dmvt', got {treatment!r}")
    if not sigma >= 0:
        raise JaxobsError(f"sigma: expected a non-negative number, got {sigma!r}")
    sys = control_affine_system_of(embedding, "the H2 design")
    names = embedding.theta_names
    box = as_box(theta_bounds, names, "theta_bounds")
    n = sys.n_states
    E, D = noise_maps(sys, E, D)
    C = np.asarray(sys.C, dtype=float)
    q = E.shape[1]
    ew = np.ones(n) if error_weight is None else np.asarray(error_weight, dtype=float)
    nw = np.ones(q) if noise_weights is None else np.asarray(noise_weights, dtype=float)
    check_shape("error_weight", ew, (n,))
    check_shape("noise_weights", nw, (q,))
    if np.any(ew <= 0) or np.any(nw < 0):
        raise JaxobsError("error_weight: expected positive entries; noise_weights: "
                          "non-negative")
    gidx = list(embedding.gain_parameters)
    tv = vertices(box)
    extra: dict[str, Any] = {}
    if treatment == "young":
        check_single_state_dependence(embedding.f_dependence)
        gamma = np.asarray(gamma, dtype=float)
        check_shape("gamma", gamma, (embedding.n_nonlinear, n))
        theta, F, G = tv, embedding.A.evaluate_numpy(tv), embedding.G.evaluate_numpy(tv)
        method = "nlpv-h2"
    else:
        from jaxobs.design.polytope import gamma_from_jacobian_bounds

        lo, hi = (np.asarray(b, dtype=float) for b in jacobian_bounds)
        hv = jacobian_vertices(lo, hi)
        theta = np.repeat(tv, len(hv), axis=0)
        H = np.tile(hv, (len(tv), 1, 1))
        F = embedding.A.evaluate_numpy(theta) + embedding.G.evaluate_numpy(theta) @ H
        G, gamma = None, gamma_from_jacobian_bounds(lo, hi)
        extra["jacobian_bounds"] = {"lower": lo.tolist(), "upper": hi.tolist()}
        method = "dmvt-h2"
    Wt = np.hstack([np.ones((len(theta), 1)), theta[:, gidx]])
    t0 = time.perf_counter()
    status, P, M, R, W, secs = solve_h2_lmi(
        F, Wt, C, E, D, sigma=sigma, G=G, gamma=gamma, error_weight=ew, noise_weights=nw,
        solver_options=solver_options)
    L = gains_from(P, R)
    bound = float(np.trace(W))
    extra.update(formulation="H2: min trace(W), E[e' Qz e] <= trace(W) at stationarity",
                 solver="CLARABEL (cvxpy)", solver_seconds=secs, n_vertices=len(theta),
                 error_weight=ew.tolist(), noise_weights=nw.tolist(), W=W.tolist(),
                 mse_bound=bound, treatment=treatment, p_min=P_MIN, m_min=M_MIN,
                 lambda_min_P=float(np.linalg.eigvalsh(P)[0]), **dict(synthesis or {}))
    head = (f"{method} (H2), sigma = {sigma:g}: status {status}, bound E[e'Qz e] <= "
            f"trace(W) = {bound:.3g}, largest gain {max(float(np.abs(x).max()) for x in L):.3g}.")
    design = Design(
        method=method, status=status, feasible=True, verified=False, mu=bound,
        sigma=float(sigma), theta_names=tuple(names), theta_bounds=bounds_dict(box, names),
        gain_parameters=tuple(names[i] for i in gidx), gamma=np.asarray(gamma, dtype=float),
        E=E, D=D, C=C, P=P, M=M, R=R, L=L, max_vertex_eig=float("nan"),
        solve_seconds=time.perf_counter() - t0, system=sys.name, synthesis=extra,
        notes=head + (" " + notes if notes else ""),
    )
    return attach_certificate(design, embedding, trajectory=trajectory, n_random=n_random,
                              check=check)
