"""Systems: general state-space models, control-affine models and their (N)LPV embeddings, as
pure JAX pytrees."""

from jaxobs.systems.base import (
    ControlAffineSystem,
    NLPVEmbedding,
    ParameterMatrix,
    QuasiLPVEmbedding,
)
from jaxobs.systems.model import StateSpaceModel
from jaxobs.systems.two_link_arm import (
    ArmParams,
    arm_nlpv,
    arm_quasi_lpv,
    two_link_arm,
)

__all__ = [
    "ArmParams",
    "ControlAffineSystem",
    "NLPVEmbedding",
    "ParameterMatrix",
    "QuasiLPVEmbedding",
    "StateSpaceModel",
    "arm_nlpv",
    "arm_quasi_lpv",
    "two_link_arm",
]
