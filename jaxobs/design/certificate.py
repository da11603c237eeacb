"""An independent numpy re-check of a design's LMI certificate (no cvxpy).

Written apart from the cvxpy model on purpose: it rebuilds each block from the saved P, M, mu
and the gains the observer will run, R(theta) = P L(theta) (so a corrupted gain is caught even
when the stored R is intact), in float64, at
- every vertex of the box (the points the LMI was imposed at),
- ``n_random`` (>= 10^4) uniform random points of the box (a check of the vertex argument),
- the scheduling values of a simulated trajectory: theta(y) from its noisy measurements when
  they are given (what the observer schedules on), else theta(x); a trajectory whose theta leaves
  the box by more than ``box_tolerance`` (relative to each parameter's width) fails.

A block B passes only when lambda_max(B) <= 0 (``DEFAULT_TOL`` = 0: a positive excess, however
small against ||B||, would void the decay claim when P is small). A solver's optimum sits on the
boundary, so ``absorb_excess`` restates a freshly solved design with an effective sigma, mu and M
that hold strictly (the excess eps moved into them: sigma' = sigma - 2 eps (1 + ||Gamma||^2) /
lambda_min(P), mu' = mu + 2 eps, M' = M + 2 eps I; recorded in ``synthesis["absorbed"]``). A design
is ``verified`` only when every point of all three sets passes, P > 0 and (nlpv) M > 0 diagonal,
mu >= 0, the stored R_j agree with P L_j, and (gain-bounded designs) every |L_j entry| <= K.
H2 designs ("nlpv-h2", "dmvt-h2", ``jaxobs.design.h2``) are checked on their own two blocks.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.design.io import Design
from jaxobs.design.polytope import jacobian_vertices, outside_box, vertices

#: Tolerance on the largest eigenvalue of a block relative to its norm (module docstring).
DEFAULT_TOL = 0.0
#: How far (relative to the box width) a trajectory's theta may leave the box (the paper's
#: printed 1/h bound 0.098 sits just above 1/(p1 p3) = 0.0979 that cos(q1 - q2) = 0 reaches).
BOX_TOLERANCE = 0.01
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


H2_METHODS = ("nlpv-h2", "dmvt-h2")
#: Methods whose nonlinearity is bounded through the Jacobian box (F = A + G H, no M).
_JACOBIAN_METHODS = ("dmvt", "dmvt-h2")


def _matrices(embedding, design: Design, theta: np.ndarray, H: np.ndarray | None):
    """F (N, n, n) and G (N, n, m) (or None) at parameter points theta (N, k)."""
    if design.method == "qlpv":
        return embedding.A.evaluate_numpy(theta), None
    A = embedding.A.evaluate_numpy(theta)
    G = embedding.G.evaluate_numpy(theta)
    if design.method in _JACOBIAN_METHODS:
        return A + G @ H, None
    return A, G


def negative_blocks(design: Design, embedding, theta: np.ndarray,
                    H: np.ndarray | None = None) -> list[np.ndarray]:
    """Every block that must be <= 0 at points theta (N, k): [(N, s, s), ...].

    Theorem 1, DMVT, quasi-LPV: the one LMI block (``lmi_blocks``); H2: block 1 and minus
    block 2 (``jaxobs.design.h2.h2_blocks``)."""
    if design.method in H2_METHODS:
        from jaxobs.design.h2 import h2_blocks

        F, G = _matrices(embedding, design, np.atleast_2d(theta), H)
        b1, b2 = h2_blocks(design, F, G, theta)
        return [b1, -b2]
    return [lmi_blocks(design, embedding, theta, H)]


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


def _eig_summary(blocks: list[np.ndarray], tol: float) -> dict[str, Any]:
    lmax, rel = [], []
    for b in blocks:
        eig = np.linalg.eigvalsh(b)
        lmax.append(eig[:, -1])
        rel.append(eig[:, -1] / np.maximum(np.abs(eig).max(axis=1), 1e-300))
    lmax, rel = np.max(lmax, axis=0), np.max(rel, axis=0)
    worst = int(np.argmax(rel))
    return {
        "ok": bool(np.all(np.isfinite(rel)) and rel.max() <= tol),
        "count": int(len(rel)),
        "failed": int(np.count_nonzero(~(rel <= tol))),
        "max_rel_eig": float(rel.max()),
        "max_eig": float(lmax.max()),
        "worst_index": worst,
    }


def _vertex_points(design: Design, box) -> tuple[np.ndarray, np.ndarray | None]:
    """theta vertices (V, k), times the Jacobian vertices (V, m, n) for the Jacobian methods."""
    tv = vertices(box)
    if design.method not in _JACOBIAN_METHODS:
        return tv, None
    hv = jacobian_vertices(*_jacobian_box(design))
    return np.repeat(tv, len(hv), axis=0), np.tile(hv, (len(tv), 1, 1))


def check_certificate(
    design: Design,
    embedding,
    *,
    trajectory=None,
    n_random: int = 10_000,
    tol: float = DEFAULT_TOL,
    box_tolerance: float = BOX_TOLERANCE,
    seed: int = 0,
) -> dict[str, Any]:
    """Re-check ``design`` against ``embedding`` in numpy; returns the report (a dict).

    Args:
        design: a ``Design`` of method "nlpv", "dmvt" or "qlpv".
        embedding: the ``NLPVEmbedding`` (nlpv, dmvt) or ``QuasiLPVEmbedding`` (qlpv) used.
        trajectory: states x (N, n) or (S, N, n) of a simulated truth, or a pair (x, y) with
            its measurements y (..., p): theta is then theta(y) (what the observer schedules
            on); without it the report's trajectory part fails (so ``verified`` is False).
        n_random: random box points (at least 10^4).
        tol: relative tolerance on the largest eigenvalue of a block (default 0: strict).
        box_tolerance: how far theta may leave the box, relative to each width.
    Report keys: tolerance, structure, consistency, vertices, random, trajectory,
    gain_bound (when bounded), verified.
    """
    if n_random < 10_000:
        raise JaxobsError(f"n_random: expected at least 10000 random points, got {n_random}")
    if design.method not in ("nlpv", "dmvt", "qlpv", *H2_METHODS):
        raise JaxobsError(f"design.method: expected nlpv, dmvt, qlpv, nlpv-h2 or dmvt-h2, got "
                          f"{design.method!r}")
    sys_name = getattr(getattr(embedding, "system", None), "name", None)
    if sys_name is not None and design.system != sys_name:
        raise JaxobsError(f"design: solved for system {design.system!r}, the embedding is of "
                          f"{sys_name!r}")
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
    if design.method in ("nlpv", "nlpv-h2"):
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
    theta_v, H_v = _vertex_points(design, box)
    report["vertices"] = _eig_summary(negative_blocks(design, embedding, theta_v, H_v), tol)

    # random points of the box (and of the Jacobian box for dmvt)
    theta_r = box[:, 0] + rng.random((n_random, len(box))) * (box[:, 1] - box[:, 0])
    H_r = None
    if design.method in _JACOBIAN_METHODS:
        lo, hi = _jacobian_box(design)
        H_r = lo + rng.random((n_random, *lo.shape)) * (hi - lo)
    report["random"] = _eig_summary(negative_blocks(design, embedding, theta_r, H_r), tol)

    # a simulated trajectory
    report["trajectory"] = _trajectory_check(design, embedding, trajectory, box, tol,
                                             box_tolerance)

    if design.gain_bound is not None:
        report["gain_bound"] = {"ok": bool(design.max_gain <= design.gain_bound),
                                "bound": design.gain_bound, "max_gain": design.max_gain}
    parts = ("structure", "consistency", "vertices", "random", "trajectory", "gain_bound")
    report["verified"] = bool(all(report[k]["ok"] for k in parts if k in report))
    return report


def _trajectory_check(design: Design, embedding, trajectory, box, tol,
                      box_tolerance) -> dict[str, Any]:
    if trajectory is None:
        return {"ok": False, "reason": "no trajectory given", "max_eig": float("nan")}
    import jax
    import jax.numpy as jnp

    states, outputs = (trajectory if isinstance(trajectory, tuple) else (trajectory, None))
    x = np.asarray(states, dtype=float)
    x = x.reshape(-1, x.shape[-1])
    if x.shape[1] != design.n_states or not np.all(np.isfinite(x)):
        raise JaxobsError(f"trajectory: expected finite states (..., {design.n_states}), "
                          f"got shape {np.shape(states)}")
    stride = max(1, -(-len(x) // MAX_TRAJECTORY_POINTS))
    x = x[::stride]
    xj = jnp.asarray(x)
    theta_of_y = getattr(embedding, "scheduling_from_output", None)
    if outputs is not None and theta_of_y is not None:
        y = np.asarray(outputs, dtype=float)
        y = y.reshape(-1, y.shape[-1])
        if y.shape[1] != design.n_outputs or len(y[::stride]) != len(x):
            raise JaxobsError(f"trajectory: measurements expected shape (..., "
                              f"{design.n_outputs}) matching the states, got "
                              f"{np.shape(outputs)}")
        theta = np.asarray(jax.vmap(theta_of_y)(jnp.asarray(y[::stride])))
        source = "theta(y) of the noisy measurements (what the observer schedules on)"
    else:
        theta = np.asarray(jax.vmap(embedding.scheduling)(xj))
        source = "theta(x) of the states" + (
            "" if outputs is None else " (the embedding has no theta(y): its parameters "
            "need unmeasured states)")
    H = None
    if design.method in _JACOBIAN_METHODS:
        H = np.asarray(jax.vmap(jax.jacfwd(embedding.nonlinearity))(xj))
    n_out, excursion = outside_box(theta, box)
    out = _eig_summary(negative_blocks(design, embedding, theta, H), tol)
    inside = excursion <= box_tolerance
    out.update(ok=bool(out["ok"] and inside), theta_from=source, outside_box=n_out,
               outside_fraction=n_out / max(len(theta), 1), max_excursion=excursion,
               box_tolerance=box_tolerance, stride=stride, points=len(theta))
    if not inside:
        out["reason"] = (f"theta leaves the box by {excursion:.3g} of its width "
                         f"(tolerance {box_tolerance:g}) on {n_out} of {len(theta)} samples")
    if design.method in _JACOBIAN_METHODS:
        lo, hi = _jacobian_box(design)
        flat = H.reshape(len(H), -1)
        jbox = np.stack([lo.ravel(), hi.ravel()], axis=1)
        out["jacobian_outside_box"] = outside_box(flat, jbox)[0]
    return out


def absorb_excess(design: Design, embedding) -> Design:
    """A freshly solved design restated so that its blocks hold strictly (module docstring).

    The largest eigenvalue eps > 0 of the vertex blocks (multi-affine in theta: the vertices
    bound the box) is absorbed, with a factor 2: Theorem 1 / DMVT / quasi-LPV move it into
    (sigma, mu, M); H2 designs into (error_weight, M) for block 1 and W for block 2. Returns
    the design unchanged when nothing exceeds 0 or the excess cannot be absorbed (sigma or the
    error weight would not stay positive): the strict check then fails, as it should.
    """
    if not (design.feasible and np.all(np.isfinite(design.P))):
        return design
    box = _points_box(design)
    theta_v, H_v = _vertex_points(design, box)
    blocks = negative_blocks(design, embedding, theta_v, H_v)
    lam_p = float(np.linalg.eigvalsh(design.P)[0])
    if lam_p <= 0:
        return design
    g2 = float(np.linalg.norm(design.gamma.T @ design.gamma, 2)) if design.gamma.size else 0.0
    with_m = design.M.size > 0
    eig1 = np.linalg.eigvalsh(blocks[0])
    eps = float(eig1[:, -1].max())
    scale = float(np.abs(eig1).max())
    shift = 2.0 * max(eps, 0.0) + 1e-13 * scale
    record: dict[str, Any] = {"excess": eps, "scale": scale}
    changes: dict[str, Any] = {}
    syn = dict(design.synthesis)
    if eps > 0:
        lose = shift * (1.0 + (g2 if with_m else 0.0))
        if with_m:
            changes["M"] = design.M + shift * np.eye(len(design.M))
        if design.method in H2_METHODS:
            weight = np.asarray(syn["error_weight"], dtype=float)
            if lose >= weight.min():
                return design
            record["error_weight_before"] = weight.tolist()
            syn["error_weight"] = (weight - lose).tolist()
        else:
            sigma = design.sigma - lose / lam_p
            if sigma <= 0:
                return design
            record.update(sigma_before=design.sigma, mu_before=design.mu)
            changes.update(sigma=sigma, mu=design.mu + shift)
    if design.method in H2_METHODS:  # block 2 >= 0: W >= Y' P^-1 Y at every vertex
        from jaxobs.design.h2 import h2_blocks

        F, G = _matrices(embedding, design, theta_v, H_v)
        b2 = h2_blocks(design, F, G, theta_v)[1]
        q = len(syn["W"])
        W = np.asarray(syn["W"], dtype=float)
        Y = b2[:, q:, :q]
        need = np.swapaxes(Y, 1, 2) @ np.linalg.solve(design.P, Y) - W
        deficit = float(np.linalg.eigvalsh(0.5 * (need + np.swapaxes(need, 1, 2)))[:, -1].max())
        record["W_deficit"] = deficit
        W = W + (2.0 * max(deficit, 0.0) + 1e-9 * np.abs(W).max()) * np.eye(q)
        syn.update(W=W.tolist(), mse_bound=float(np.trace(W)))
        changes["mu"] = float(np.trace(W))
    if eps <= 0 and design.method not in H2_METHODS:
        return design
    syn["absorbed"] = record
    return design.replace(synthesis=syn, **changes)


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
