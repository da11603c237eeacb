"""The design on a system that is not the arm: no scheduling parameter (n_theta = 0) and
several noise channels (q > 1), the shapes a user's own system brings."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import jaxobs
from jaxobs._validation import JaxobsError
from jaxobs.bounds import empirical_bounds
from jaxobs.design.baselines import design_dmvt
from jaxobs.design.certificate import check_certificate, lmi_blocks
from jaxobs.design.h2 import design_h2
from jaxobs.design.io import load_design, save_design
from jaxobs.design.nlpv_lmi import design_nlpv
from jaxobs.systems.model import StateSpaceModel

A = np.array([[0.0, 1.0], [-1.0, -0.5]])
G = np.array([[0.0], [-2.0]])


@pytest.fixture(scope="module")
def pendulum():
    """x1' = x2, x2' = -x1 - 0.5 x2 - 2 sin x1; y = x1; E = [I2 0], D = [0 1] (q = 3)."""
    system = jaxobs.ControlAffineSystem(
        lambda x: jnp.asarray(A) @ x + jnp.asarray(G[:, 0]) * jnp.sin(x[0]), None,
        np.array([[1.0, 0.0]]), name="pendulum")
    P = jaxobs.ParameterMatrix
    return jaxobs.NLPVEmbedding(
        system, (), lambda x: jnp.zeros((0,)), P([()], A[None]), P([()], G[None]),
        P([()], np.zeros((1, 2, 0))), lambda x: jnp.sin(x[:1]))


def test_separate_noises_and_no_parameter_give_a_verified_design(pendulum, tmp_path):
    assert pendulum.system.n_noises == 3 and pendulum.n_theta == 0
    x = np.stack([np.sin(np.linspace(0, 6, 200)), np.cos(np.linspace(0, 6, 200))], axis=1)
    bounds = empirical_bounds(x, pendulum)
    assert set(bounds) == {"x1", "x2"}  # no parameter: states only
    d = design_nlpv(pendulum, {}, np.array([[1.0, 0.0]]), sigma=0.1, gain_bound=50.0,
                    trajectory=x)
    assert d.feasible and d.verified, d.checks
    assert d.checks["vertices"]["count"] == 1  # the empty box has one vertex
    # the noise block is -mu I_q (not -mu 1 1'): the certificate's block at the vertex
    blk = lmi_blocks(d, pendulum, np.zeros((1, 0)))[0]
    np.testing.assert_allclose(blk[2:5, 2:5], -d.mu * np.eye(3))
    assert np.linalg.eigvalsh(blk)[-1] <= 1e-7 * np.abs(np.linalg.eigvalsh(blk)).max()
    save_design(d, tmp_path / "d.json")
    again = load_design(tmp_path / "d.json")
    assert again.theta_names == () and check_certificate(again, pendulum, trajectory=x)["verified"]


@pytest.mark.parametrize("design, label", [
    (lambda e: design_nlpv(e, {}, np.ones((1, 2))), "the NLPV LMI design"),
    (lambda e: design_dmvt(e, {}, (np.zeros((1, 2)), np.ones((1, 2)))), "the DMVT LMI design"),
    (lambda e: design_h2(e, {}, np.ones((1, 2))), "the H2 design"),
])
def test_designs_refuse_an_embedding_of_a_model_that_is_not_control_affine(pendulum, design,
                                                                           label):
    """The LMIs need the drift and input matrix of a ControlAffineSystem: a general
    StateSpaceModel in the embedding is refused in one line naming the embedding."""
    general = StateSpaceModel(lambda x, u: pendulum.system.vector_field(x, u), n_states=2,
                              C=np.array([[1.0, 0.0]]))
    with pytest.raises(JaxobsError, match=f"^embedding: {label} needs a control-affine system "
                                          r"\(ControlAffineSystem\), got a StateSpaceModel$"):
        design(dataclasses.replace(pendulum, system=general))
