"""The EKF's NEES/NIS study output: consistent on a linear-Gaussian scenario (the Euler
transition is the simulation's), and the band catches a wrong R."""

import jax.numpy as jnp

from jaxobs.estimators import ekf as E
from jaxobs.simulate import Scenario
from jaxobs.study.consistency_table import ekf_consistency, plot_consistency
from jaxobs.systems import ControlAffineSystem

A = jnp.array([[0.0, 1.0], [-4.0, -0.4]])


def scenario():
    system = ControlAffineSystem(lambda x: A @ x, lambda x: jnp.zeros((2, 1)), C=[[1.0, 0.0]],
                                 name="oscillator")
    return Scenario(system, [1.0, 0.0], 0.01, 2.0, "paper", 0.05)


def test_nees_and_nis_inside_their_bands_and_a_wrong_r_outside(tmp_path):
    sc = scenario()
    summary, curves = ekf_consistency(sc, 40, chunk=20, x0_hat=[1.0, 0.0])
    assert summary["diverged"] == 0 and curves["nees"].shape == (201,)
    for key in ("nees", "nis"):
        s = summary[key]
        # per step: the seed average inside the 95% band at about 95% of the steps (the
        # time-averaged band assumes independent steps: NEES is autocorrelated, it is not used)
        assert s["seeds"] == 40 and s["fraction_inside"] > 0.85, (key, s)
    Q, R = E.noise_statistics(sc)
    wrong = E.ekf_config(sc.system, sc.dt, Q, 0.1 * R)
    bad, _ = ekf_consistency(sc, 40, chunk=40, config=wrong, x0_hat=[1.0, 0.0])
    assert bad["nis"]["fraction_above"] > 0.9 and bad["nees"]["fraction_inside"] < 0.5, bad
    plot_consistency({"ekf": curves}, [summary], tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 0


def test_scored_filter_equals_nees_of_the_stored_covariances():
    """NEES computed inside the fast path's step (``ScoredFilter``, the unrolled Cholesky) equals
    e^T P^-1 e of the per-seed run's stored P (4 states: the Cholesky path)."""
    import numpy as np

    from jaxobs.consistency import normalized_squares
    from jaxobs.estimators.base import run_batched
    from jaxobs.simulate import paper_scenario, simulate
    from jaxobs.study.consistency_table import covariance_filter, squares_runner

    sc = paper_scenario(t_final=0.05)
    tr = simulate(sc, 3)
    est = covariance_filter("ukf", sc.system, E.config_for(sc))
    ref = run_batched(est, tr.y, tr.t, outputs=("P", "nis"))
    nees, nis = squares_runner(est, tr.t, None, np.zeros(4), chunk=4)(tr.y, tr.x)
    want = normalized_squares(ref.x_hat - tr.x, ref.diagnostics["P"])
    np.testing.assert_allclose(nees, want, rtol=1e-9)
    np.testing.assert_allclose(nis, ref.diagnostics["nis"], rtol=1e-9)
