"""An independent numpy re-check of a design's LMI certificate (no cvxpy).

Written apart from the cvxpy model on purpose: it rebuilds each block from the saved P, M, mu
and the gains the observer will run, R(theta) = P L(theta) (so a corrupted gain is caught even
when the stored R is intact), in float64, at
- every vertex of the box (the points the LMI was imposed at),
- ``n_random`` (>= 10^4) uniform random points of the box (a check of the vertex argument),
- the scheduling values of a simulated trajectory (which may leave the box: reported).

A block B passes when lambda_max(B) <= tol * ||B||_2 (tol = ``DEFAULT_TOL``, relative to the
block's scale, since the solver's own accuracy is relative). A design is ``verified`` only when
every point of all three sets passes, P > 0 and (nlpv) M > 0 diagonal, mu >= 0, the stored R_j
agree with P L_j, and (gain-bounded designs) every |L_j entry| <= K.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.design.io import Design
from jaxobs.design.polytope import jacobian_vertices, outside_box, vertices

#: Relative tolerance on the largest eigenvalue of a block (see the module docstring).
DEFAULT_TOL = 1e-7
#: Relative tolerance on ||P L_j - R_j|| / ||R_j|| (the saved R against the saved L).
CONSISTENCY_TOL = 1e-6
#: At most this many trajectory samples are checked (evenly strided).
MAX_TRAJECTORY_POINTS = 20_000


def _points_box(design: Design) -> np.ndarray:
    box = np.array([design.theta_bounds[n] for n in design.theta_names], dtype=float)
    return box.reshape(len(design.theta_names), 2)  # (0, 2) when there is no parameter


def _jacobian_box(design: Design) -> tuple[np.ndarray, np.ndarray]:
    jb = design.synthesis.get("jacobian_bounds")
    if not jb:
        raise JaxobsError("design: a dmvt design needs synthesis['jacobian_bounds']")
    return np.asarray(jb["lower"], dtype=float), np.asarray(jb["upper"], dtype=float)


def _matrices(embedding, design: Design, theta: np.ndarray, H: np.ndarray | None):
    """F (N, n, n) and G (N, n, m) (or None) at parameter points theta (N, k)."""
    if design.method == "qlpv":
        return embedding.A.evaluate_numpy(theta), None
    A = embedding.A.evaluate_numpy(theta)
    G = embedding.G.evaluate_numpy(theta)
    if design.method == "dmvt":
        return A + G @ H, None
    return A, G


def lmi_blocks(design: Design, embedding, theta: np.ndarray,
               H: np.ndarray | None = None) -> np.ndarray:
    """The design's LMI blocks at points theta (N, k) (and Jacobians H (N, m, n) for dmvt).

    Returns (N, s, s): s = n + q (+ m for nlpv). Uses R(theta) = P L(theta).
    """
    P, M, mu, sigma = design.P, design.M, design.mu, design.sigma
    E, D, C = design.E, design.D, design.C
    n, q = E.shape
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    F, G = _matrices(embedding, design, theta, H)
    gidx = list(design.gain_indices())
    L = np.broadcast_to(design.L[0], (len(theta), *design.L[0].shape))
    if gidx:
        L = L + np.einsum("nj,jab->nab", theta[:, gidx], np.stack(design.L[1:]))
    R = P @ L  # (N, n, p)
    PF = P @ F
    S = PF + np.swapaxes(PF, 1, 2) - R @ C - np.swapaxes(R @ C, 1, 2) + sigma * P
    if G is not None:
        S = S + design.gamma.T @ M @ design.gamma
    Y = P @ E - R @ D  # (N, n, q)
    N = theta.shape[0]
    m = 0 if G is None else G.shape[2]
    out = np.zeros((N, n + q + m, n + q + m))
    out[:, :n, :n] = S
    out[:, :n, n:n + q] = Y
    out[:, n:n + q, :n] = np.swapaxes(Y, 1, 2)
    out[:, n:n + q, n:n + q] = -mu * np.eye(q)
    if m:
        PG = P @ G
        out[:, :n, n + q:] = PG
        out[:, n + q:, :n] = np.swapaxes(PG, 1, 2)
        out[:, n + q:, n + q:] = -M
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def _eig_summary(blocks: np.ndarray, tol: float) -> dict[str, Any]:
    eig = np.linalg.eigvalsh(blocks)
    lmax = eig[:, -1]
    scale = np.maximum(np.abs(eig).max(axis=1), 1e-300)
    rel = lmax / scale
    worst = int(np.argmax(rel))
    return {
        "ok": bool(np.all(np.isfinite(rel)) and rel.max() <= tol),
        "count": int(len(rel)),
        "failed": int(np.count_nonzero(~(rel <= tol))),
        "max_rel_eig": float(rel.max()),
        "max_eig": float(lmax.max()),
        "worst_index": worst,
    }


def _dmvt_vertices(design: Design) -> tuple[np.ndarray, np.ndarray]:
    """theta vertices x Jacobian vertices: (V, k) and (V, m, n)."""
    tv = vertices(_points_box(design))
    hv = jacobian_vertices(*_jacobian_box(design))
    return np.repeat(tv, len(hv), axis=0), np.tile(hv, (len(tv), 1, 1))


def check_certificate(
    design: Design,
    embedding,
    *,
    trajectory=None,
    n_random: int = 10_000,
    tol: float = DEFAULT_TOL,
    seed: int = 0,
) -> dict[str, Any]:
    """Re-check ``design`` against ``embedding`` in numpy; returns the report (a dict).

    Args:
        design: a ``Design`` of method "nlpv", "dmvt" or "qlpv".
        embedding: the ``NLPVEmbedding`` (nlpv, dmvt) or ``QuasiLPVEmbedding`` (qlpv) used.
        trajectory: states (N, n) or (S, N, n) of a simulated truth; without it the report's
            trajectory part fails (so ``verified`` is False).
        n_random: random box points (at least 10^4).
        tol: relative tolerance on the largest eigenvalue of a block.
    Report keys: tolerance, structure, consistency, vertices, random, trajectory,
    gain_bound (when bounded), verified.
    """
    if n_random < 10_000:
        raise JaxobsError(f"n_random: expected at least 10000 random points, got {n_random}")
    if design.method not in ("nlpv", "dmvt", "qlpv"):
        raise JaxobsError(f"design.method: expected nlpv, dmvt or qlpv, got {design.method!r}")
    names = getattr(embedding, "theta_names", None)
    if names is None:  # a quasi-LPV embedding (an empty theta_names is a valid n_theta = 0)
        names = getattr(embedding, "rho_names", ())
    if tuple(names) != tuple(design.theta_names):
        raise JaxobsError(f"embedding: its parameters {tuple(names)} differ from the design's "
                          f"{design.theta_names}")
    rng = np.random.default_rng(seed)
    box = _points_box(design)
    report: dict[str, Any] = {
        "tolerance": tol,
        "criterion": "lambda_max(block) <= tolerance * ||block||_2 at every point, "
                     "blocks rebuilt in numpy with R(theta) = P L(theta)",
    }

    # structure
    P = design.P
    finite = all(np.all(np.isfinite(a)) for a in (P, design.M, *design.L, *design.R))
    lam_p = float(np.linalg.eigvalsh(0.5 * (P + P.T))[0]) if finite else float("nan")
    sym = float(np.max(np.abs(P - P.T)) / max(np.max(np.abs(P)), 1e-300)) if finite else np.inf
    structure = {"lambda_min_P": lam_p, "P_asymmetry": sym, "mu": design.mu, "finite": finite}
    ok = finite and lam_p > 0 and sym <= 1e-12 and np.isfinite(design.mu) and design.mu >= 0
    if design.method == "nlpv":
        M = design.M
        off = float(np.max(np.abs(M - np.diag(np.diag(M))))) if M.size else 0.0
        structure.update(M_min=float(np.min(np.diag(M))) if M.size else None, M_offdiag=off)
        ok = ok and M.size > 0 and off == 0.0 and float(np.min(np.diag(M))) > 0
    structure["ok"] = bool(ok)
    report["structure"] = structure

    # consistency of the stored R with P L
    res = [np.linalg.norm(P @ Lj - Rj) / max(np.linalg.norm(Rj), 1e-300)
           for Lj, Rj in zip(design.L, design.R, strict=True)] if finite else [np.inf]
    report["consistency"] = {"ok": bool(max(res) <= CONSISTENCY_TOL),
                             "max_rel_residual": float(max(res)), "tolerance": CONSISTENCY_TOL}

    if not finite:
        for key in ("vertices", "random", "trajectory"):
            report[key] = {"ok": False, "reason": "non-finite matrices", "max_eig": float("nan")}
        report["verified"] = False
        return report

    # vertices
    if design.method == "dmvt":
        theta_v, H_v = _dmvt_vertices(design)
    else:
        theta_v, H_v = vertices(box), None
    report["vertices"] = _eig_summary(lmi_blocks(design, embedding, theta_v, H_v), tol)

    # random points of the box (and of the Jacobian box for dmvt)
    theta_r = box[:, 0] + rng.random((n_random, len(box))) * (box[:, 1] - box[:, 0])
    H_r = None
    if design.method == "dmvt":
        lo, hi = _jacobian_box(design)
        H_r = lo + rng.random((n_random, *lo.shape)) * (hi - lo)
    report["random"] = _eig_summary(lmi_blocks(design, embedding, theta_r, H_r), tol)

    # a simulated trajectory
    report["trajectory"] = _trajectory_check(design, embedding, trajectory, box, tol)

    if design.gain_bound is not None:
        report["gain_bound"] = {"ok": bool(design.max_gain <= design.gain_bound),
                                "bound": design.gain_bound, "max_gain": design.max_gain}
    parts = ("structure", "consistency", "vertices", "random", "trajectory", "gain_bound")
    report["verified"] = bool(all(report[k]["ok"] for k in parts if k in report))
    return report


def _trajectory_check(design: Design, embedding, trajectory, box, tol) -> dict[str, Any]:
    if trajectory is None:
        return {"ok": False, "reason": "no trajectory given", "max_eig": float("nan")}
    import jax
    import jax.numpy as jnp

    x = np.asarray(trajectory, dtype=float)
    x = x.reshape(-1, x.shape[-1])
    if x.shape[1] != design.n_states or not np.all(np.isfinite(x)):
        raise JaxobsError(f"trajectory: expected finite states (..., {design.n_states}), "
                          f"got shape {np.shape(trajectory)}")
    stride = max(1, -(-len(x) // MAX_TRAJECTORY_POINTS))
    x = x[::stride]
    xj = jnp.asarray(x)
    theta = np.asarray(jax.vmap(embedding.scheduling)(xj))
    H = None
    if design.method == "dmvt":
        H = np.asarray(jax.vmap(jax.jacfwd(embedding.nonlinearity))(xj))
    n_out, excursion = outside_box(theta, box)
    out = _eig_summary(lmi_blocks(design, embedding, theta, H), tol)
    out.update(outside_box=n_out, max_excursion=excursion, stride=stride)
    if design.method == "dmvt":
        lo, hi = _jacobian_box(design)
        flat = H.reshape(len(H), -1)
        jbox = np.stack([lo.ravel(), hi.ravel()], axis=1)
        out["jacobian_outside_box"] = outside_box(flat, jbox)[0]
    return out


#: A certificate of infeasibility counts when its margin c0 exceeds this fraction of its scale
#: (the sum of the magnitudes of the terms that make up c0), and, without a gain bound (free R),
#: when the coefficient of R it leaves is at most this fraction of its parts.
INFEASIBILITY_TOL = 1e-6


def check_infeasibility(data, cert) -> dict[str, Any]:
    """Re-check a dual certificate of infeasibility (``design.infeasibility``) in numpy.

    data: the reduced vertex LMI (``infeasibility.LMIData``); cert: its multipliers Z (V, s, s)
    and a (J+1, p). Z is projected on the PSD cone and normalized to sum tr Z_v = 1; every other
    multiplier is derived from Z (and a) by matching the Lagrangian's coefficients of P, M and R,
    so the Lagrangian is the constant c0 for every (P, M, R) by construction. The certificate
    is verified when Z >= 0, the derived multipliers of P >= p I and M >= m I are >= 0, the gain
    multipliers are PSD (built as rank-one completions) and c0 > 0 by more than
    ``INFEASIBILITY_TOL`` of its scale: then no (P, M, R, mu) satisfies the LMI.
    Returns a report: verified, margin (c0), relative_margin, min_eig_Y, min_zeta,
    free_gain_residual (no gain bound only), reason.
    """
    F, W, C = (np.asarray(a, dtype=float) for a in (data.F, data.W, data.C))
    V, n, _ = F.shape
    p, J1 = C.shape[0], W.shape[1]
    m = 0 if data.G is None else np.asarray(data.G).shape[2]
    Z = np.asarray(cert.Z, dtype=float)
    if Z.shape != (V, n + m, n + m) or not np.all(np.isfinite(Z)):
        return {"verified": False, "reason": f"multipliers Z: expected finite {(V, n + m, n + m)}, "
                f"got {Z.shape}"}
    w, U = np.linalg.eigh(0.5 * (Z + np.swapaxes(Z, 1, 2)))
    Z = (U * np.clip(w, 0.0, None)[:, None, :]) @ np.swapaxes(U, 1, 2)
    total = float(np.trace(Z, axis1=1, axis2=2).sum())
    if not total > 0:
        return {"verified": False, "reason": "multipliers Z are zero after the PSD projection"}
    Z = Z / total
    Z11 = Z[:, :n, :n]
    S_P = F @ Z11 + Z11 @ np.swapaxes(F, 1, 2) + data.sigma * Z11
    zeta = np.zeros(0)
    if m:
        G, gamma = np.asarray(data.G, dtype=float), np.asarray(data.gamma, dtype=float)
        Z12 = Z[:, :n, n:]
        S_P = S_P + G @ np.swapaxes(Z12, 1, 2) + Z12 @ np.swapaxes(G, 1, 2)
        zeta = (np.einsum("in,vnk,ik->i", gamma, Z11, gamma)
                - np.einsum("vii->i", Z[:, n:, n:]))
    S_P = S_P.sum(axis=0)
    X = -2.0 * np.einsum("vj,vnk,pk->jnp", W, Z11, C)  # coefficient of R_j: (J+1, n, p)
    Y, cost, report = S_P, 0.0, {}
    K = data.gain_bound
    if K is None:
        parts = 2.0 * np.einsum("vj,vnk,pk->jnp", np.abs(W), np.abs(Z11), np.abs(C))
        residual = float(np.abs(X).max() / max(parts.max(), 1e-300))
        report["free_gain_residual"] = residual
    elif data.gain_norm == "column":
        a = np.asarray(cert.a, dtype=float)
        if a.shape != (J1, p):
            return {"verified": False, "reason": f"multipliers a: expected {(J1, p)}, "
                    f"got {a.shape}"}
        for j in range(J1):
            for c in range(p):
                h = X[j, :, c] / 2.0
                nh = float(np.linalg.norm(h))
                aj = a[j, c] if a[j, c] > 0 else nh / K
                if nh > 0:
                    Y = Y - np.outer(h, h) / aj  # [[a, h'], [h, h h'/a]] is PSD
                    cost += K**2 * data.p_min * aj
    else:
        cost = sum(2.0 * K * data.p_min * float(np.linalg.svd(X[j] / 2.0, compute_uv=False).sum())
                   for j in range(J1))  # [[(H'H)^1/2, H'], [H, (HH')^1/2]] is PSD
    Y = 0.5 * (Y + Y.T)
    min_eig_Y = float(np.linalg.eigvalsh(Y)[0])
    min_zeta = float(zeta.min()) if m else None
    c0 = data.p_min * float(np.trace(Y)) + data.m_min * float(zeta.sum()) - cost
    scale = (data.p_min * float(np.abs(np.linalg.eigvalsh(S_P)).sum())
             + data.m_min * float(np.abs(zeta).sum()) + cost)
    rel = c0 / max(scale, 1e-300)
    report.update(margin=c0, relative_margin=rel, min_eig_Y=min_eig_Y, min_zeta=min_zeta,
                  n_points=int(V), tolerance=INFEASIBILITY_TOL)
    if min_eig_Y < 0:
        reason = f"the multiplier of P >= p I is not PSD (lambda_min {min_eig_Y:.3g})"
    elif m and min_zeta < 0:
        reason = f"a multiplier of M >= m I is negative ({min_zeta:.3g})"
    elif K is None and report["free_gain_residual"] > INFEASIBILITY_TOL:
        reason = (f"the coefficient of the free gains R is not zero (relative "
                  f"{report['free_gain_residual']:.3g})")
    elif not rel > INFEASIBILITY_TOL:
        reason = f"margin c0 = {c0:.3g} (relative {rel:.3g}) is not positive"
    else:
        reason = (f"dual certificate checked in numpy over {V} points: Lagrangian = c0 = "
                  f"{c0:.3g} > 0 (relative {rel:.2g}) for every P, M, R, mu")
        report.update(verified=True, reason=reason)
        return report
    report.update(verified=False, reason=reason)
    return report
