"""Offline observer design (numpy + cvxpy/Clarabel); it meets the estimators only via ``Design``.

    design_nlpv(embedding, theta_bounds, gamma, *, sigma, gain_bound=None, E=None, D=None)
    design_dmvt(embedding, theta_bounds, jacobian_bounds, *, sigma, gain_bound=None, ...)
    design_quasi_lpv(quasi_lpv_embedding, rho_bounds, *, sigma, gain_bound=None, ...)
    gain_tradeoff(embedding, theta_bounds, gamma, *, gain_bounds=..., sigma, ...)
    design_h2(embedding, theta_bounds, gamma, *, treatment="young"|"dmvt", ...)  (H2 variant)
    check_certificate(design, embedding, *, trajectory=(x, y), n_random=10_000) -> report dict
    arm_design_inputs(bounds=None) -> ArmDesignInputs (the arm's bounds, Gamma, trajectory)
    table1(inputs=None, *, sigma, gain_bound=100) -> (rows, markdown); table1_rows, table1_markdown

Names are imported lazily, so ``from jaxobs.design.io import load_design`` does not load cvxpy.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Design": "io", "load_design": "io", "save_design": "io", "design_from_json": "io",
    "noise_maps_name": "io", "design_h2": "h2", "noise_intensity_weights": "h2",
    "absorb_excess": "certificate",
    "design_nlpv": "nlpv_lmi", "gain_tradeoff": "nlpv_lmi", "InfeasibleDesign": "nlpv_lmi",
    "TradeoffPoint": "nlpv_lmi", "solve_vertex_lmi": "nlpv_lmi", "DEFAULT_SIGMA": "constants",
    "design_dmvt": "baselines", "design_quasi_lpv": "baselines",
    "check_certificate": "certificate", "lmi_blocks": "certificate",
    "arm_design_inputs": "defaults", "ArmDesignInputs": "defaults",
    "table1": "table1", "table1_rows": "table1", "table1_markdown": "table1",
    "tradeoff_rows": "table1", "tradeoff_markdown": "table1", "design_summary": "table1",
    "PAPER_THETA_BOUNDS": "polytope", "vertices": "polytope", "jacobian_bounds": "polytope",
    "gamma_from_jacobian_bounds": "polytope", "read_bounds_file": "polytope",
    "box_from_bounds": "polytope",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        module = importlib.import_module(f"jaxobs.design.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module 'jaxobs.design' has no attribute {name!r}")
