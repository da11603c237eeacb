"""Evidence that the vertex LMI has no solution: a Lagrange dual (Farkas) certificate.

A solver's "infeasible" verdict depends on its last iterates, and so on the processor's rounding
(Clarabel says "infeasible" for the arm's K = 2 point on one CPU and stops with a numerical error
on another). This module searches for a certificate with a separate, well-posed SDP; the
certificate is then re-checked in plain numpy by ``certificate.check_infeasibility`` and only a
checked one lets a design be called infeasible.

The problem (``nlpv_lmi.solve_vertex_lmi``): find P, diagonal M, R_j, mu with, at every point v,

    B_v = [[He(P F_v - R_v C) + sigma P + Gamma' M Gamma,  P E - R_v D,  P G_v],
           [*, -mu I, 0], [*, *, -M]] <= 0,   R_v = sum_j W[v, j] R_j,
    P >= p I,  M >= m I,  and the gain constraints  [[K^2 p, r'], [r, P]] >= 0  per column r of
    each R_j ("column") or  [[K p I, R_j'], [R_j, K p I]] >= 0  ("spectral").

Deleting the noise row and column of B_v (a principal submatrix, so still <= 0 when B_v is)
leaves a problem without mu: a certificate for that reduced problem covers every mu. Its
certificate is Z_v >= 0 (n+m square, sum_v tr Z_v = 1) with multipliers for the other
constraints such that the Lagrangian

    sum_v <Z_v, B_v> - <Y, P - p I> - sum_i zeta_i (M_ii - m) - sum <H, gain block>

is a positive constant c0 for every (P, M, R): it is <= 0 at any feasible point, a
contradiction. The multipliers of P, M and R follow from Z by matching coefficients
(``certificate.check_infeasibility`` does that from Z and the gain multipliers' scalars alone),
so the solver's output enters the proof only through Z and a.
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import cvxpy as cp
import numpy as np

#: Margin asked of the derived multipliers Y >= DUAL_MARGIN I and zeta >= DUAL_MARGIN (with
#: sum tr Z_v = 1), so that rounding in the independent re-check cannot flip their sign.
DUAL_MARGIN = 1e-6
#: Clarabel settings of the second search when the first returns no checked certificate.
SECOND_TRY = {"static_regularization_constant": 1e-7, "equilibrate_enable": False}


class InfeasibilityCertificate(NamedTuple):
    """Dual multipliers found by ``search_certificate``.

    Z: (V, n+m, n+m) PSD, one per point; a: (J+1, p) scalars of the column-gain multipliers
    (empty for "spectral" or no gain bound); status: the search SDP's cvxpy status.
    """

    Z: np.ndarray | None
    a: np.ndarray | None
    status: str


class LMIData(NamedTuple):
    """The data of the reduced vertex LMI (module docstring).

    F (V, n, n), W (V, J+1), C (p, n), G (V, n, m) or None, gamma (m, n) or None, sigma,
    gain_bound K or None, gain_norm, p_min, m_min.
    """

    F: np.ndarray
    W: np.ndarray
    C: np.ndarray
    G: np.ndarray | None
    gamma: np.ndarray | None
    sigma: float
    gain_bound: float | None
    gain_norm: str
    p_min: float
    m_min: float


def _sym(x):
    return 0.5 * (x + x.T)


def search_certificate(data: LMIData, solver_options=None) -> InfeasibilityCertificate:
    """Maximize the certificate's margin c0 over the dual multipliers (Clarabel).

    Returns the multipliers whatever their margin (``certificate.check_infeasibility``
    decides); Z and a are None when the search returns none (its status says why: an
    "infeasible" search means no certificate exists, e.g. for a feasible LMI).
    """
    F, W, C = data.F, data.W, data.C
    V, n, _ = F.shape
    p, J1 = C.shape[0], W.shape[1]
    m = 0 if data.G is None else data.G.shape[2]
    Z = [cp.Variable((n + m, n + m), PSD=True) for _ in range(V)]
    cons = [sum(cp.trace(z) for z in Z) == 1]
    S_P = 0
    zeta = 0
    X = [0] * J1  # coefficient of R_j: -2 sum_v W[v, j] Z11_v C'
    for v in range(V):
        Z11 = Z[v][:n, :n]
        S_P = S_P + F[v] @ Z11 + Z11 @ F[v].T + data.sigma * Z11
        if m:
            Z12 = Z[v][:n, n:]
            S_P = S_P + data.G[v] @ Z12.T + Z12 @ data.G[v].T
            zeta = zeta + cp.diag(data.gamma @ Z11 @ data.gamma.T) - cp.diag(Z[v][n:, n:])
        for j in range(J1):
            X[j] = X[j] - 2 * W[v, j] * (Z11 @ C.T)
    Y = S_P
    cost = 0
    a = None
    if data.gain_bound is None:
        cons += [x == 0 for x in X]
    elif data.gain_norm == "column":
        K = float(data.gain_bound)
        a = cp.Variable((J1, p), nonneg=True)
        for j in range(J1):
            for c in range(p):
                h = cp.reshape(X[j][:, c] / 2, (n, 1), order="C")
                Hpp = cp.Variable((n, n), symmetric=True)
                cons.append(cp.bmat([[cp.reshape(a[j, c], (1, 1), order="C"), h.T],
                                     [h, Hpp]]) >> 0)
                Y = Y - Hpp
        cost = K**2 * data.p_min * cp.sum(a)
    else:
        K = float(data.gain_bound)
        cost = 2 * K * data.p_min * sum(cp.normNuc(x / 2) for x in X)
    Ys = (Y + Y.T) / 2
    cons.append(Ys >> DUAL_MARGIN * np.eye(n))
    if m:
        cons.append(zeta >= DUAL_MARGIN)
    c0 = data.p_min * cp.trace(Ys) - cost + (data.m_min * cp.sum(zeta) if m else 0)
    problem = cp.Problem(cp.Maximize(c0), cons)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            problem.solve(solver=cp.CLARABEL, **dict(solver_options or {}))
    except cp.error.SolverError:
        return InfeasibilityCertificate(None, None, "solver_error")
    if Z[0].value is None:
        return InfeasibilityCertificate(None, None, str(problem.status))
    Zs = np.stack([_sym(np.asarray(z.value)) for z in Z])
    a_val = np.zeros((0, p)) if a is None else np.asarray(a.value, dtype=float)
    return InfeasibilityCertificate(Zs, a_val, str(problem.status))


def prove_infeasible(data: LMIData, solver_options=None) -> dict[str, Any]:
    """Search a certificate and check it independently -> the check's report.

    The report (``certificate.check_infeasibility``) has ``verified`` (True only for a certificate
    that passes every check in numpy), ``margin`` (c0 > 0 proves infeasibility), the residuals and
    a one-line ``reason``; ``search_status`` is the search SDP's status.
    """
    from jaxobs.design.certificate import check_infeasibility

    report: dict[str, Any] = {"verified": False}
    for options in (dict(solver_options or {}), dict(solver_options or {}, **SECOND_TRY)):
        cert = search_certificate(data, options)
        if cert.Z is None:
            report = {"verified": False, "search_status": cert.status,
                      "reason": f"the certificate search returned no multipliers (status "
                                f"{cert.status})"}
        else:
            report = check_infeasibility(data, cert)
            report["search_status"] = cert.status
        if report["verified"] or cert.status == "infeasible":
            break
    return report
