"""The comparison designs of Table 1, each returning a ``Design`` like Theorem 1.

Both use the same dissipation inequality as Theorem 1 (V' + sigma V - mu |w|^2 <= 0 with
V = e' P e, so mu bounds the L2 gain from w to e as in ``nlpv_lmi``), the same normalisation
(as printed: P >= 1e-6 I; gain-bounded: P >= I) and the same gain bound; only the treatment of
the nonlinearity differs.

(a) DMVT / convex embedding (``design_dmvt``). By the differential mean value theorem,
    f(x) - f(x^) = H e with H in the box of f's Jacobian bounds over a state box (for f_i
    depending on x_i only, H is diagonal), so the error obeys
    e' = (A(theta) + G(theta) H - L(theta) C) e + (E - L(theta) D) w, and the LMI

        [[He(P (A + G H) - R(theta) C) + sigma P, P E - R(theta) D], [*, -mu I]] <= 0

    is imposed at every vertex of (theta box) x (Jacobian box): it is multi-affine in
    (theta, H) jointly, so these vertices cover both boxes. No Young step, no Gamma, no M.
(b) Polytopic quasi-LPV (``design_quasi_lpv``): x' = A(rho) x + B(rho) u with the paper's 10
    scheduling functions, L(rho) = L0 + sum_i rho_i L_i, the LMI
    [[He(P A(rho) - R(rho) C) + sigma P, P E - R(rho) D], [*, -mu I]] <= 0 at all 2^10 = 1024
    vertices of the rho box. It assumes rho known (rho5, rho6, rho9, rho10 depend on the
    unmeasured velocities, so an observer would have to schedule on estimates).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from jaxobs._validation import JaxobsError, check_positive, check_shape
from jaxobs.design.io import Design
from jaxobs.design.nlpv_lmi import (
    DEFAULT_SIGMA,
    as_box,
    attach_certificate,
    finish_design,
    formulation,
    noise_maps,
    solve_vertex_lmi,
)
from jaxobs.design.polytope import gamma_from_jacobian_bounds, jacobian_vertices, vertices
from jaxobs.systems.base import control_affine_system_of


def design_dmvt(
    embedding,
    theta_bounds,
    jacobian_bounds,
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
    """The DMVT (convex embedding) observer LMI on an NLPV embedding -> ``Design`` "dmvt".

    Args:
        embedding: ``NLPVEmbedding``; theta_bounds: {name: [lo, hi]} or (n_theta, 2).
        jacobian_bounds: (lower, upper), each (m, n): bounds of df_i/dx_j over the state box
            (``polytope.jacobian_bounds``); entries with lower == upper are fixed.
        Other arguments as ``design_nlpv``.
    """
    check_positive("sigma", sigma)
    sys = control_affine_system_of(embedding, "the DMVT LMI design")
    names = embedding.theta_names
    box = as_box(theta_bounds, names, "theta_bounds")
    m, n = embedding.n_nonlinear, sys.n_states
    try:
        lo, hi = (np.asarray(b, dtype=float) for b in jacobian_bounds)
    except (TypeError, ValueError):
        raise JaxobsError("jacobian_bounds: expected (lower, upper), each (m, n)") from None
    check_shape("jacobian_bounds[0]", lo, (m, n))
    check_shape("jacobian_bounds[1]", hi, (m, n))
    if np.any(lo > hi) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise JaxobsError("jacobian_bounds: expected finite lower <= upper entrywise")
    E, D = noise_maps(sys, E, D)
    C = np.asarray(sys.C, dtype=float)
    tv, hv = vertices(box), jacobian_vertices(lo, hi)
    theta = np.repeat(tv, len(hv), axis=0)
    H = np.tile(hv, (len(tv), 1, 1))
    F = embedding.A.evaluate_numpy(theta) + embedding.G.evaluate_numpy(theta) @ H
    gidx = list(embedding.gain_parameters)
    W = np.hstack([np.ones((len(theta), 1)), theta[:, gidx]])
    p_min, _, extra = formulation(gain_bound, gain_norm, p_min)
    sol = solve_vertex_lmi(F, W, C, E, D, sigma=sigma, gain_bound=gain_bound,
                           gain_norm=gain_norm, p_min=p_min, method="dmvt (convex embedding)",
                           solver_options=solver_options)
    extra.update(p_min=p_min, n_vertices=len(theta), gain_norm=gain_norm,
                 jacobian_bounds={"lower": lo.tolist(), "upper": hi.tolist()},
                 **dict(synthesis or {}))
    design = finish_design(
        "dmvt", sol, sigma=sigma, theta_names=names, theta_box=box, gain_parameters=gidx,
        gamma=gamma_from_jacobian_bounds(lo, hi), E=E, D=D, C=C, gain_bound=gain_bound,
        system_name=sys.name, synthesis=extra, notes=notes,
    )
    return attach_certificate(design, embedding, trajectory=trajectory, n_random=n_random,
                              check=check)


def design_quasi_lpv(
    embedding,
    rho_bounds,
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
    """The polytopic observer LMI on a quasi-LPV embedding (2^n_rho vertices) -> "qlpv".

    Args:
        embedding: ``QuasiLPVEmbedding`` (A affine or multi-affine in rho).
        rho_bounds: {rho name: [lo, hi]} or (n_rho, 2). Other arguments as ``design_nlpv``.
    The gain is L(rho) = L0 + sum_i rho_i L_i (all rho are gain parameters).
    """
    check_positive("sigma", sigma)
    sys = control_affine_system_of(embedding, "the quasi-LPV LMI design")
    names = embedding.rho_names
    box = as_box(rho_bounds, names, "rho_bounds")
    E, D = noise_maps(sys, E, D)
    C = np.asarray(sys.C, dtype=float)
    verts = vertices(box)
    W = np.hstack([np.ones((len(verts), 1)), verts])
    p_min, _, extra = formulation(gain_bound, gain_norm, p_min)
    sol = solve_vertex_lmi(embedding.A.evaluate_numpy(verts), W, C, E, D, sigma=sigma,
                           gain_bound=gain_bound, gain_norm=gain_norm, p_min=p_min,
                           method="qlpv (polytopic quasi-LPV)", solver_options=solver_options)
    extra.update(p_min=p_min, n_vertices=len(verts), gain_norm=gain_norm,
                 **dict(synthesis or {}))
    design = finish_design(
        "qlpv", sol, sigma=sigma, theta_names=names, theta_box=box,
        gain_parameters=list(range(len(names))), gamma=np.zeros((0, sys.n_states)), E=E, D=D,
        C=C, gain_bound=gain_bound, system_name=sys.name, synthesis=extra, notes=notes,
    )
    return attach_certificate(design, embedding, trajectory=trajectory, n_random=n_random,
                              check=check)
