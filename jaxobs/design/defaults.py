"""The inputs of the arm's designs: bounds, Gamma, Jacobian bounds and a check trajectory.

Defaults (each recorded in ``ArmDesignInputs.sources`` and in the design file's synthesis):
- theta box: the paper's printed bounds (``PAPER_THETA_BOUNDS``), as Theorem 1 was solved on;
- state box (for Gamma and the DMVT Jacobian box): the empirical range of the nominal
  (noise-free) trajectory of the paper scenario, as the paper took its bounds from "the
  observation of nominal trajectory", widened to hold the observer's initial state x^(0) = 0
  (the mean value steps need the segment from x^ to x inside the box). It gives
  Gamma = diag(1, 1, 2 max|x3|, 2 max|x4|) = diag(1, 1, 2, 2.033);
- rho box (quasi-LPV baseline): the empirical range of rho on the same nominal trajectory;
- noise maps: ``noise_maps`` "shared" (E = 1_4, D = 1_2, the paper's Theorem 1 study and its
  Table 1) or "separate" (E = [I4 0], D = [0 I2], the EKF section's truth that Table 2's rows
  run on); the embedding, the LMI and the check trajectory all use the same one;
- check trajectory: the paper scenario's noisy truth with those noise maps, seed 0, states and
  measurements (the certificate schedules on theta(y), as the observer does).
A bounds file (``jaxobs bounds`` format) replaces the theta box (all theta names required), the
state box (x1..xn, all or none) and the rho box (rho1..rho10, all or none).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.design.polytope import (
    PAPER_THETA_BOUNDS,
    bounds_dict,
    box_from_bounds,
    gamma_from_jacobian_bounds,
    hull_with_point,
    jacobian_bounds,
)


class ArmDesignInputs(NamedTuple):
    """What the arm's designs need. Boxes are {name: (lo, hi)}; gamma (m, n); jacobian
    (lower, upper) each (m, n); check_states (S, N+1, n) and check_outputs (S, N+1, p) of the
    check trajectory; noise_maps "shared" or "separate"."""

    embedding: object
    quasi_lpv: object
    theta_bounds: dict
    state_bounds: dict
    rho_bounds: dict
    gamma: np.ndarray
    jacobian: tuple[np.ndarray, np.ndarray]
    check_states: np.ndarray
    sources: dict
    check_outputs: np.ndarray | None = None
    noise_maps: str = "shared"

    @property
    def check_trajectory(self):
        """(states, measurements) for ``check_certificate(trajectory=...)``."""
        return (self.check_states, self.check_outputs)


def _group(bounds: Mapping, names, what: str, src: str):
    present = [n for n in names if n in bounds]
    if not present:
        return None
    if len(present) != len(names):
        missing = [n for n in names if n not in bounds]
        raise JaxobsError(f"{src}: {what} bounds must be given for all of {', '.join(names)} "
                          f"or none; missing {', '.join(missing)}")
    return box_from_bounds(bounds, names, src)


def arm_design_inputs(
    bounds: Mapping | None = None, *, bounds_source: str = "bounds", check_seeds: int = 1,
    noise_maps: str = "shared",
) -> ArmDesignInputs:
    """Bounds, Gamma and check trajectory for the paper's arm (module docstring).

    ``bounds``: an optional {name: [lo, hi]} dict as ``jaxobs bounds`` writes it (read with
    ``polytope.read_bounds_file``); ``bounds_source`` names it in messages. ``noise_maps``:
    "shared" (default, the paper's Theorem 1 study) or "separate".
    """
    from jaxobs.simulate import paper_scenario, simulate
    from jaxobs.systems.two_link_arm import arm_nlpv, arm_quasi_lpv

    if noise_maps not in ("shared", "separate"):
        raise JaxobsError(f"noise_maps: expected 'shared' or 'separate', got {noise_maps!r}")
    emb, qlpv = arm_nlpv(noise=noise_maps), arm_quasi_lpv(noise=noise_maps)
    state_names = [f"x{i + 1}" for i in range(emb.system.n_states)]
    nominal = np.asarray(simulate(paper_scenario(noise_maps="shared", variance=0.0), 1).x[0])
    check = simulate(paper_scenario(noise_maps=noise_maps), check_seeds)
    noisy, outputs = np.asarray(check.x), np.asarray(check.y)
    sources = {}
    given = dict(bounds or {})
    if bounds is not None:
        theta_box = box_from_bounds(given, emb.theta_names, bounds_source)
        sources["theta_bounds"] = f"{bounds_source}"
    else:
        theta_box = box_from_bounds(PAPER_THETA_BOUNDS, emb.theta_names, "paper bounds")
        sources["theta_bounds"] = "the paper's printed bounds"
    state_box = _group(given, state_names, "state", bounds_source)
    if state_box is None:
        state_box = np.stack([nominal.min(axis=0), nominal.max(axis=0)], axis=1)
        sources["state_bounds"] = "nominal (noise-free) trajectory of the paper scenario"
    else:
        sources["state_bounds"] = f"{bounds_source}"
    rho_box = _group(given, qlpv.rho_names, "rho", bounds_source)
    if rho_box is None:
        import jax

        rho = np.asarray(jax.vmap(qlpv.scheduling)(nominal))
        rho_box = np.stack([rho.min(axis=0), rho.max(axis=0)], axis=1)
        sources["rho_bounds"] = "nominal (noise-free) trajectory of the paper scenario"
    else:
        sources["rho_bounds"] = f"{bounds_source}"
    jac_box = hull_with_point(state_box, np.zeros(len(state_names)))
    sources["jacobian_box"] = "state box widened to hold the observer's x^(0) = 0"
    maps = "E = 1_4, D = 1_2" if noise_maps == "shared" else "E = [I4 0], D = [0 I2]"
    sources["check_trajectory"] = (f"paper scenario, {noise_maps} noise ({maps}), seeds "
                                   f"0..{check_seeds - 1}, theta(y) from its measurements")
    lo, hi = jacobian_bounds(emb.nonlinearity, jac_box, emb.f_dependence)
    return ArmDesignInputs(
        embedding=emb, quasi_lpv=qlpv,
        theta_bounds=bounds_dict(theta_box, emb.theta_names),
        state_bounds=bounds_dict(jac_box, state_names),
        rho_bounds=bounds_dict(rho_box, qlpv.rho_names),
        gamma=gamma_from_jacobian_bounds(lo, hi), jacobian=(lo, hi), check_states=noisy,
        sources=sources, check_outputs=outputs, noise_maps=noise_maps,
    )
