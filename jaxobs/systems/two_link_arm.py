"""The paper's two-link robot arm: nonlinear model, quasi-LPV (10 parameters) and quasi-NLPV forms.

State x = (q1, q2, dq1, dq2), input u = torques (2), output y = (q1, q2):

    ddq = M(q)^-1 (g(q) - c(q, dq) + p7 u),   g = (-p4 sin q1, -p5 sin q2)

with M = [[p1, p2 cos(q1-q2)], [p2 cos(q1-q2), p3]] and h = det M. The quasi-NLPV form uses
theta = (theta1, theta2, theta3, inv_h) = (cos(q1-q2), sin(q1-q2), theta1*theta2, 1/h) and
carries the two corrections of PAPER-NOTES.md (A[2,3] = p2 p6 theta1/h, B[3,1] = p1/h) and the
factor p7 on B. Every matrix entry is a product of distinct parameters (multi-affine).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax.tree_util import Partial

from jaxobs.systems.base import (
    ControlAffineSystem,
    NLPVEmbedding,
    ParameterMatrix,
    QuasiLPVEmbedding,
)

STATE_NAMES = ("q1", "q2", "dq1", "dq2")
THETA_NAMES = ("theta1", "theta2", "theta3", "inv_h")
RHO_NAMES = tuple(f"rho{i}" for i in range(1, 11))


class ArmParams(NamedTuple):
    """p1..p3 inertias, p4, p5 gravity scalings, p6 friction, p7 input scaling (paper's values)."""

    p1: float = 5.6794
    p2: float = 1.473
    p3: float = 1.7985
    p4: float = 0.4
    p5: float = 0.4
    p6: float = 2.0
    p7: float = 1.0


def _mass_inverse(p: ArmParams, q):
    c = jnp.cos(q[0] - q[1])
    h = p.p1 * p.p3 - p.p2**2 * c**2
    return jnp.array([[p.p3, -p.p2 * c], [-p.p2 * c, p.p1]]) / h


def arm_drift(p: ArmParams, x):
    """fbar(x) = (dq, M^-1 (g - c)); x: (4,) -> (4,), written out (no 2x2 matmul under vmap)."""
    q1, q2, dq1, dq2 = x[0], x[1], x[2], x[3]
    c, s = jnp.cos(q1 - q2), jnp.sin(q1 - q2)
    inv_h = 1.0 / (p.p1 * p.p3 - p.p2**2 * c**2)
    r1 = -p.p4 * jnp.sin(q1) - (p.p2 * s * dq2**2 + p.p6 * dq1)  # (g - c)_1
    r2 = -p.p5 * jnp.sin(q2) - (-p.p2 * s * dq1**2 + p.p6 * (dq2 - dq1))  # (g - c)_2
    ddq1 = (p.p3 * r1 - p.p2 * c * r2) * inv_h
    ddq2 = (-p.p2 * c * r1 + p.p1 * r2) * inv_h
    return jnp.stack([dq1, dq2, ddq1, ddq2])


def arm_input_matrix(p: ArmParams, x):
    """Bbar(x) = [0; p7 M^-1]; x: (4,) -> (4, 2)."""
    return jnp.vstack([jnp.zeros((2, 2), x.dtype), p.p7 * _mass_inverse(p, x[:2])])


def arm_params(params=ArmParams()) -> ArmParams:
    """``params`` (an ``ArmParams`` or 7 numbers) as float64 array leaves (traced values stay
    traced): what ``two_link_arm`` stores."""
    if len(params) != len(ArmParams._fields):
        from jaxobs._validation import JaxobsError

        raise JaxobsError(f"params: expected the 7 numbers p1..p7, got {len(params)}")
    from jaxobs._validation import device_array

    return ArmParams(*(device_array(v) for v in params))


def two_link_arm(params: ArmParams = ArmParams(), noise: str = "separate") -> ControlAffineSystem:
    """The arm as a control-affine system with y = (q1, q2).

    noise: "separate" (w in R^6: process noise on every state, measurement noise on every
    output, E = [I4 0], D = [0 I2]; the EKF section) or "shared" (one scalar w with E = 1_4,
    D = 1_2; the NLPV section and Theorem 1's default).
    p1..p7 are array leaves of the system (``system.drift.args[0]``, an ``ArmParams`` of ()
    arrays; ``arm_params_of``): a system with other values of the same shapes reuses a compiled
    run, and ``jax.grad`` / ``jax.vmap`` reach them through any estimator built on it: build
    the system inside the differentiated function, ``two_link_arm(ArmParams(p6=p6))`` (the
    drift and the input matrix each hold the leaves, so a derivative w.r.t. the system's
    pytree comes in two parts, one per function).
    """
    if noise not in ("separate", "shared"):
        from jaxobs._validation import JaxobsError

        raise JaxobsError(f"noise: expected 'separate' or 'shared', got {noise!r}")
    p = arm_params(params)
    C = np.hstack([np.eye(2), np.zeros((2, 2))])
    E, D = (None, None) if noise == "separate" else (np.ones((4, 1)), np.ones((2, 1)))
    return ControlAffineSystem(
        Partial(arm_drift, p),
        Partial(arm_input_matrix, p),
        C,
        E,
        D,
        n_inputs=2,
        state_names=STATE_NAMES,
        input_names=("tau1", "tau2"),
        name="two_link_arm",
    )


def arm_params_of(system: ControlAffineSystem) -> ArmParams:
    """The ``ArmParams`` leaves of a ``two_link_arm`` system."""
    return system.drift.args[0]


def _theta_from_angles(p: ArmParams, q):
    c, s = jnp.cos(q[0] - q[1]), jnp.sin(q[0] - q[1])
    return jnp.stack([c, s, c * s, 1.0 / (p.p1 * p.p3 - p.p2**2 * c**2)])


def _theta_from_state(p: ArmParams, x):
    return _theta_from_angles(p, x[:2])


def arm_nonlinearity(x):
    """f(x) = (sin x1, sin x2, x3^2, x4^2)."""
    return jnp.stack([jnp.sin(x[0]), jnp.sin(x[1]), x[2] ** 2, x[3] ** 2])


@functools.lru_cache(maxsize=32)
def arm_nlpv(params: ArmParams = ArmParams(), noise: str = "shared") -> NLPVEmbedding:
    """The quasi-NLPV form with theta = (theta1, theta2, theta3, inv_h); L affine in theta1..3.

    noise: the noise maps of the embedded system (default "shared": E = 1_4, D = 1_2, as in
    the paper's Theorem 1 study).
    """
    p = ArmParams(*map(float, params))
    t1, t2, t3, ih = range(4)

    def mat(shape, entries):
        out = {}
        for (r, c), mono, val in entries:
            key = tuple(sorted(mono))
            out.setdefault(key, np.zeros(shape))[r, c] += val
        return ParameterMatrix.from_dict(shape, out)

    A = mat(
        (4, 4),
        [
            ((0, 2), (), 1.0),
            ((1, 3), (), 1.0),
            ((2, 2), (ih,), -p.p3 * p.p6),
            ((2, 2), (t1, ih), -p.p2 * p.p6),
            ((2, 3), (t1, ih), p.p2 * p.p6),  # corrected: the paper prints p6 theta1 / h
            ((3, 2), (ih,), p.p1 * p.p6),
            ((3, 2), (t1, ih), p.p2 * p.p6),
            ((3, 3), (ih,), -p.p1 * p.p6),
        ],
    )
    G = mat(
        (4, 4),
        [
            ((2, 0), (ih,), -p.p3 * p.p4),
            ((2, 1), (t1, ih), p.p2 * p.p5),
            ((2, 2), (t3, ih), -p.p2**2),
            ((2, 3), (t2, ih), -p.p3 * p.p2),
            ((3, 0), (t1, ih), p.p2 * p.p4),
            ((3, 1), (ih,), -p.p1 * p.p5),
            ((3, 2), (t2, ih), p.p1 * p.p2),
            ((3, 3), (t3, ih), p.p2**2),
        ],
    )
    B = mat(
        (4, 2),
        [
            ((2, 0), (ih,), p.p3 * p.p7),
            ((2, 1), (t1, ih), -p.p2 * p.p7),
            ((3, 0), (t1, ih), -p.p2 * p.p7),
            ((3, 1), (ih,), p.p1 * p.p7),  # corrected: the paper prints p3 / h
        ],
    )
    return NLPVEmbedding(
        two_link_arm(p, noise),
        THETA_NAMES,
        functools.partial(_theta_from_state, p),
        A,
        G,
        B,
        arm_nonlinearity,
        np.eye(4, dtype=bool),
        scheduling_from_output=functools.partial(_theta_from_angles, p),
        gain_parameters=(t1, t2, t3),
    )


def _rho(p: ArmParams, x):
    q1, q2, dq1, dq2 = x
    c, s = jnp.cos(q1 - q2), jnp.sin(q1 - q2)
    ih = 1.0 / (p.p1 * p.p3 - p.p2**2 * c**2)
    sinc1 = jnp.sinc(q1 / jnp.pi)  # sin(q1)/q1, continuous at 0
    sinc2 = jnp.sinc(q2 / jnp.pi)
    return ih * jnp.stack(
        [
            jnp.ones_like(c),
            c,
            sinc1,
            c * sinc2,
            -(p.p2**2) * s * c * dq1 - p.p6 * (p.p3 + p.p2 * c),
            -p.p3 * s * dq2 + p.p6 * c,
            c * sinc1,
            sinc2,
            p.p1 * p.p2 * s * dq1 + p.p6 * (p.p1 + p.p2 * c),
            p.p2**2 * s * c * dq2 - p.p1 * p.p6,
        ]
    )


@functools.lru_cache(maxsize=32)
def arm_quasi_lpv(params: ArmParams = ArmParams(), noise: str = "shared") -> QuasiLPVEmbedding:
    """The quasi-LPV form of the paper (10 scheduling functions rho1..rho10), A and B affine."""
    p = ArmParams(*map(float, params))
    A = {(): np.zeros((4, 4))}
    A[()][0, 2] = A[()][1, 3] = 1.0
    B = {(): np.zeros((4, 2))}

    def put(d, idx, r, c, val, shape):
        d.setdefault((idx,), np.zeros(shape))[r, c] += val

    for r, c, idx, val in [
        (2, 0, 2, -p.p3 * p.p4),
        (2, 1, 3, p.p2 * p.p5),
        (2, 2, 4, 1.0),
        (2, 3, 5, p.p2),
        (3, 0, 6, p.p2 * p.p4),
        (3, 1, 7, -p.p1 * p.p5),
        (3, 2, 8, 1.0),
        (3, 3, 9, 1.0),
    ]:
        put(A, idx, r, c, val, (4, 4))
    for r, c, idx, val in [
        (2, 0, 0, p.p3 * p.p7),
        (2, 1, 1, -p.p2 * p.p7),
        (3, 0, 1, -p.p2 * p.p7),
        (3, 1, 0, p.p1 * p.p7),
    ]:
        put(B, idx, r, c, val, (4, 2))
    return QuasiLPVEmbedding(
        two_link_arm(p, noise),
        RHO_NAMES,
        functools.partial(_rho, p),
        ParameterMatrix.from_dict((4, 4), A),
        ParameterMatrix.from_dict((4, 2), B),
    )
