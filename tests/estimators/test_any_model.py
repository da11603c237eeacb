"""Any model runs through ``montecarlo``: drifts with an index-array gather, a linear solve (a mass
matrix), ``lax.cond``, ``lax.fori_loop`` and ``lax.while_loop``. The fast batched path computes
what it does not cover under ``vmap`` over the seeds (noted in the run's ``extra``), and equals the
per-seed filter to 1e-10."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxobs.estimators import ekf as E
from jaxobs.estimators import iekf as IE
from jaxobs.estimators import mhe as MH
from jaxobs.estimators import nlpv as NL
from jaxobs.estimators import ukf as UK
from jaxobs.estimators.base import run, run_batched
from jaxobs.simulate import Scenario, paper_scenario, simulate
from jaxobs.study.montecarlo import montecarlo, prepare_estimator, run_estimator_on_truth
from jaxobs.systems.base import ControlAffineSystem, NLPVEmbedding
from jaxobs.systems.two_link_arm import arm_nlpv


def _pendulum_map(z):
    return z + 0.1 * jnp.array([z[1], -jnp.sin(z[0])])


def gather(x):
    return jnp.array([1.0, -1.0]) * x[jnp.array([1, 0])] - 0.5 * jnp.sin(x) * jnp.array([0, 1])


def solve(x):  # M(x) x'' = -k x - c v with a state-dependent mass matrix
    M = jnp.array([[2.0, 0.3], [0.3, 1.0]]) + 0.1 * jnp.diag(jnp.cos(x))
    return jnp.linalg.solve(M, jnp.array([x[1], -x[0] - 0.2 * x[1]]))


def cond(x):
    return jax.lax.cond(x[0] > 0, lambda z: jnp.array([z[1], -z[0]]),
                        lambda z: jnp.array([z[1], -2.0 * z[0]]), x) - 0.1 * x


def fori(x):
    return jax.lax.fori_loop(0, 3, lambda i, z: _pendulum_map(z), x) - x


def while_loop(x):
    def body(c):
        return c[0] + 1, _pendulum_map(c[1])

    return jax.lax.while_loop(lambda c: c[0] < 3, body, (0, x))[1] - x


def fixed_point(x):  # a while loop whose trip count depends on the seed's state
    def body(c):
        return c[0] + 1, 0.5 * jnp.cos(c[1]) + 0.1 * x

    return jax.lax.while_loop(lambda c: (c[0] < 50) & (jnp.max(jnp.abs(c[1] - body(c)[1]))
                                                       > 1e-12), body, (0, x))[1] - x


MODELS = {"gather": gather, "solve": solve, "cond": cond, "fori_loop": fori,
          "while_loop": while_loop, "fixed_point": fixed_point}
#: what runs under vmap over the seeds (the rest is evaluated entry by entry; each construct
#: alone against vmap: test_entrywise.test_covered_or_under_vmap)
FALLBACK = "primitive 'gather', primitive 'lu', primitive 'while' under vmap over the seeds"
PLAIN = {"ekf": E.ekf, "ekf-cd": E.ekf_cd, "iekf": IE.iekf, "ukf": UK.ukf}


def scenario(drift):
    system = ControlAffineSystem(drift, None, np.array([[1.0, 0.0]]), name="user model")
    return Scenario(system, np.array([0.8, 0.0]), 0.02, 0.12, "paper", 0.01 * np.eye(3))


def every_construct(x):
    return sum(f(x) for f in MODELS.values())


def check_batched(sc, estimator, plain, **options):
    """The registered estimator's batched run on 3 seeds equals the per-seed filter under vmap;
    returns the fallback notes of the run."""
    tr = simulate(sc, 3)
    prepared = prepare_estimator(estimator, sc, tr.t, tr.u, chunk=3, **options)
    _, x_hat = prepared.run(tr.y)
    want = run_batched(plain, tr.y, tr.t, tr.u).x_hat
    assert np.all(np.isfinite(x_hat))
    np.testing.assert_allclose(x_hat, want, rtol=0, atol=1e-10)
    return prepared.extra.get("fallback", [])


@pytest.mark.parametrize("estimator", ["ekf", "ekf-cd", "iekf", "ukf"])
def test_every_construct_through_each_filter(estimator):
    sc = scenario(every_construct)
    plain = PLAIN[estimator](sc.system, E.config_for(sc, solver="heun"))
    options = {"solver": "heun"} if estimator == "ekf-cd" else {}
    notes = check_batched(sc, estimator, plain, **options)
    want = FALLBACK if estimator != "ukf" else FALLBACK.replace(  # the sigma points' solves
        "'lu', ", "'lu', primitive 'triangular_solve', ")  # carry a batch axis: not covered
    assert notes == [f"step: {want}"], notes


def test_every_construct_through_the_nlpv_observer():
    """The arm's embedding with f(x) = (sin x1, sin x2, x3^2, x4^2) written through the five."""
    emb = arm_nlpv(noise="shared")

    def f(x):
        z = x[jnp.array([3, 2, 1, 0])][::-1]
        s = jax.lax.cond(z[0] > 1e3, lambda v: v, jnp.sin, z[:2])
        sq = jax.lax.fori_loop(0, 1, lambda i, v: v * v, z[2:])
        sq = jax.lax.while_loop(lambda c: c[0] < 1, lambda c: (c[0] + 1, c[1]), (0, sq))[1]
        return jnp.linalg.solve(2.0 * jnp.eye(4), 2.0 * jnp.concatenate([s, sq]))

    user = NLPVEmbedding(emb.system, emb.theta_names, emb.scheduling, emb.A, emb.G, emb.B, f,
                         emb.f_dependence, scheduling_from_output=emb.scheduling_from_output,
                         gain_parameters=emb.gain_parameters)
    sc = paper_scenario(t_final=0.02, noise_maps="shared")
    design = NL.paper_gains_design(emb)
    cfg = NL.nlpv_config(sc.dt, solver="heun")
    plain = NL.nlpv_observer(user, design, cfg, use_input=False)
    # the paper's printed gains have no P to verify: run explicitly unverified, as Table 2 does
    notes = check_batched(sc, "nlpv", plain, design=design, embedding=user, solver="heun",
                          allow_unverified=True)
    assert notes == [], notes  # the solve with a constant matrix: its LU folded


def test_every_construct_through_the_mhe():
    """The MHE batches its windows by vmap of its own per-seed solve (jaxobs.estimators.mhe):
    montecarlo's batched run equals each seed run alone by the per-seed ``Estimator``."""
    sc = scenario(every_construct)
    tr = simulate(sc, 2)
    t_hat, x_hat, _ = run_estimator_on_truth("mhe", sc, tr.t, tr.y, tr.u, mhe_dt=0.04,
                                             horizon=3)
    assert x_hat.shape == (2, 4, 2) and np.all(np.isfinite(x_hat))
    config = MH.noise_model_config(sc, 0.04, horizon=3)
    idx = MH.mhe_sample_indices(tr.t, 0.04)
    np.testing.assert_allclose(t_hat, np.asarray(tr.t)[idx], rtol=0, atol=0)
    per_seed = MH.make_mhe(sc.system, config, sc.dt)
    for i in range(2):
        one = run(per_seed, tr.y[i], tr.t, tr.u).x_hat
        np.testing.assert_allclose(x_hat[i], np.asarray(one)[idx], rtol=0, atol=1e-10)


def test_montecarlo_reports_the_fallback():
    out = montecarlo("ekf", scenario=scenario(fixed_point), seeds=3)
    assert out["diverged"] == 0
    assert out["fallback"] == ["step: primitive 'while' under vmap over the seeds"]
