"""The NLPV observer's designs as the study runs them: the default design, theta(y) clipped into a
design's box, and the check of a design where it is used (``verify_design_for_run``).

    design = default_design(noise_maps="separate")        # DMVT, K = 100 (the sweep's best)
    design, record = verify_design_for_run(design, embedding_for(sc.system), sc)

A design is re-verified on the truth it runs on: the certificate on theta(y) of seed 0 of the
run's scenario, the system's name and the noise maps; the verdict replaces ``verified``, and an
unverified or mismatched design is refused unless explicitly allowed (then recorded).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxobs._validation import JaxobsError, check_choice


def embedding_for(system, *, clip_box=None):
    """The NLPV embedding of a known system (the two-link arm) with the same noise maps.

    ``clip_box`` (n_theta, 2): the observer schedules on theta(y) clipped into this box (the
    design's), so every theta it uses is one the LMI was solved for (``clip_scheduling``).
    """
    from jaxobs.systems.two_link_arm import arm_nlpv

    if system.name != "two_link_arm":
        raise JaxobsError(f"system {system.name!r}: no NLPV embedding is known for it; pass "
                          "embedding= to the nlpv estimator")
    E = np.asarray(system.E)
    noise = "shared" if E.shape[1] == 1 else "separate"
    emb = arm_nlpv(noise=noise)
    if not np.allclose(np.asarray(emb.system.C), np.asarray(system.C)):
        raise JaxobsError("system: its C differs from the arm's; pass embedding=")
    return emb if clip_box is None else clip_scheduling(emb, clip_box)


def clip_scheduling(embedding, box):
    """``embedding`` whose theta(y) is clipped into ``box`` (n_theta, 2) (theta(x) unchanged)."""
    import functools

    from jaxobs.systems.base import NLPVEmbedding

    box = np.asarray(box, dtype=float)
    if box.shape != (len(embedding.theta_names), 2):
        raise JaxobsError(f"clip_box: expected shape ({len(embedding.theta_names)}, 2), got "
                          f"{box.shape}")
    return NLPVEmbedding(
        embedding.system, embedding.theta_names, embedding.scheduling, embedding.A,
        embedding.G, embedding.B, embedding.nonlinearity, embedding.f_dependence,
        scheduling_from_output=functools.partial(_clipped, embedding.scheduling_from_output,
                                                 tuple(map(tuple, box))),
        gain_parameters=embedding.gain_parameters)


def _clipped(theta_of_y, box, y):
    lo, hi = jnp.asarray(box).T
    return jnp.clip(theta_of_y(y), lo, hi)


#: The designs ``default_design`` solves (``kind``) and what each is.
DESIGN_KINDS = {
    "dmvt": "DMVT design (Theorem 1's L2 LMI with the differential mean value treatment of f, "
            "gains bounded by K)",
    "h2": "H2 design (DMVT treatment, min trace of the error-covariance bound, noise-intensity "
          "weights)",
    "theorem1": "Theorem 1 (gains bounded by K)",
}
#: The kind the nlpv estimator runs by default (the best of the sweep in the README's reading).
DEFAULT_DESIGN_KIND = "dmvt"
DEFAULT_DESIGN_LABEL = (f"{DESIGN_KINDS[DEFAULT_DESIGN_KIND]}, K = 100, sigma = 0.01, the "
                        "paper's theta box, theta(y) clipped into it")


def default_design(embedding=None, *, noise_maps: str = "separate",
                   kind: str = DEFAULT_DESIGN_KIND, gain_bound: float | None = 100.0,
                   sigma: float | None = None, scenario=None, inputs=None):
    """The design the nlpv estimator runs when none is given, solved for ``noise_maps``.

    kind (``DESIGN_KINDS``): "dmvt" (default, the best of the sweep): ``design_dmvt`` with
    every gain entry bounded by ``gain_bound``, sigma default 0.01; "h2": ``design_h2`` with
    the DMVT treatment, noise weights from the noise intensities of ``scenario`` (default the
    paper scenario with these noise maps), sigma default 0; "theorem1": ``design_nlpv`` with
    ``gain_bound``, sigma default 0.01. All on ``inputs`` (default ``arm_design_inputs`` with
    these noise maps: the paper's theta box, Gamma and the Jacobian box of the nominal
    trajectory); the certificate is checked on theta(y) clipped into the theta box, which is
    how the observer schedules by default.
    """
    from jaxobs.design.defaults import arm_design_inputs
    from jaxobs.simulate import paper_scenario

    check_choice("kind", kind, tuple(DESIGN_KINDS))
    a = arm_design_inputs(noise_maps=noise_maps) if inputs is None else inputs
    emb = a.embedding if embedding is None else embedding
    clipped = clip_scheduling(emb, [a.theta_bounds[n] for n in emb.theta_names])
    kw = {"trajectory": a.check_trajectory,
          "synthesis": {"bounds_sources": a.sources, "state_bounds": a.state_bounds,
                        "scheduling": "theta(y) clipped into theta_bounds", "kind": kind}}
    if kind == "h2":
        from jaxobs.design.h2 import design_h2, noise_intensity_weights

        sc = paper_scenario(noise_maps=noise_maps) if scenario is None else scenario
        return design_h2(clipped, a.theta_bounds, treatment="dmvt", jacobian_bounds=a.jacobian,
                         sigma=0.0 if sigma is None else sigma,
                         noise_weights=noise_intensity_weights(sc), **kw)
    from jaxobs.design.baselines import design_dmvt
    from jaxobs.design.nlpv_lmi import DEFAULT_SIGMA, design_nlpv

    sigma = DEFAULT_SIGMA if sigma is None else sigma
    if kind == "dmvt":
        return design_dmvt(clipped, a.theta_bounds, a.jacobian, gain_bound=gain_bound,
                           sigma=sigma, **kw)
    return design_nlpv(clipped, a.theta_bounds, a.gamma, gain_bound=gain_bound, sigma=sigma,
                       **kw)


def verify_design_for_run(design, embedding, scenario, *, allow_unverified: bool = False,
                          flag: str = "--allow-unverified-design, or allow_unverified=True"):
    """Re-check ``design`` where it is used: the certificate on seed 0 of ``scenario`` (theta(y)
    from its noisy measurements), the system and the noise maps of the run's truth (each
    channel up to a positive scale).

    The verdict replaces ``design.verified``. A design that is unverified, solved for another
    system or for other noise maps is refused (``JaxobsError``) unless ``allow_unverified``;
    then every problem is returned as a warning. Returns (design, record for the results).
    """
    from jaxobs.design.certificate import check_certificate
    from jaxobs.design.io import noise_maps_name, same_noise_model
    from jaxobs.simulate import simulate

    system = scenario.system
    problems = []
    if design.system != system.name:
        problems.append(f"solved for system {design.system!r}, the run's is {system.name!r}")
    run_maps = noise_maps_name(system.E, system.D)
    if not same_noise_model(design.E, design.D, system.E, system.D):
        problems.append(f"solved for noise maps {design.noise_maps!r}, the run's truth has "
                        f"{run_maps!r}")
    report = None
    if not problems and not np.all(np.isfinite(design.P)):
        problems.append("no certificate to check: P is not given (gains only, e.g. the "
                        "paper's printed ones)")
    elif not problems:
        check = simulate(scenario, 1)
        try:
            report = check_certificate(design, embedding,
                                       trajectory=(np.asarray(check.x), np.asarray(check.y)))
        except JaxobsError as exc:
            problems.append(f"no certificate to check ({exc})")
    if report is not None and not report["verified"]:
        failed = [k for k, v in report.items() if isinstance(v, dict) and v.get("ok") is False]
        why = report.get("trajectory", {}).get("reason")
        problems.append("not verified by the certificate check (failed: "
                        f"{', '.join(failed)}{'; ' + why if why else ''})")
    verified = bool(report is not None and report["verified"])
    record = {"method": design.method, "status": design.status, "noise_maps": design.noise_maps,
              "run_noise_maps": run_maps, "gain_bound": design.gain_bound,
              "max_gain": design.max_gain, "file_verified": design.verified,
              "verified": verified, "allowed_unverified": bool(allow_unverified and problems),
              "warnings": problems}
    if report is not None:
        tr = report["trajectory"]
        record["trajectory_check"] = {
            k: tr.get(k) for k in ("theta_from", "outside_box", "outside_fraction",
                                   "max_excursion", "box_tolerance", "ok")}
    if problems and not allow_unverified:
        raise JaxobsError(f"design ({design.method}): {'; '.join(problems)}; refused (pass "
                          f"{flag} to run it anyway, recorded in the results)")
    return design.replace(verified=verified, checks=report or design.checks), record
