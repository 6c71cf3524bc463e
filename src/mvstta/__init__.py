"""mvstta: test-time adaptation for multi-view stereo via meta-auxiliary learning (MVS-TTA).

Wrap any MVS model in two lines (the defaults are the validated recipe; any TTAConfig field overrides one)::

    from mvstta import TTAWrapper, PhotometricConsistencyLoss
    tta = TTAWrapper(model, PhotometricConsistencyLoss())
    out = tta(imgs, proj_matrices, depth_values)
"""

from ._checks import input_checks, set_input_checks
from .adapters import (
    CascadeAdapter,
    ExpectationDepth,
    GeoMVSNetAdapter,
    ModelAdapter,
    ModelSplit,
    MVSFormerPPAdapter,
    PhotoTarget,
    ProjectionAdapter,
    auto_adapter,
)
from .config import AUTO, COARSEST_REGULARIZER, Guard, TTAConfig
from .geometry import cascade_proj_matrices, compose_projection, decompose_projection, inverse_warp, relative_pose
from .losses import (
    CascadeDepthLoss,
    ExpectationDepthLoss,
    HypothesisCrossEntropyLoss,
    PhotometricConsistencyLoss,
    PhotometricMaps,
)
from .meta import MetaAuxTrainer
from .metrics import DepthMetricAccumulator, depth_metrics
from .runtime import PYTORCH_RUNTIME, Runtime
from .tta import TTAWrapper

__version__ = "0.1.0"

__all__ = [
    "AUTO",
    "COARSEST_REGULARIZER",
    "CascadeAdapter",
    "CascadeDepthLoss",
    "DepthMetricAccumulator",
    "ExpectationDepth",
    "GeoMVSNetAdapter",
    "Guard",
    "MVSFormerPPAdapter",
    "ExpectationDepthLoss",
    "HypothesisCrossEntropyLoss",
    "MetaAuxTrainer",
    "ModelAdapter",
    "ModelSplit",
    "PhotoTarget",
    "PhotometricConsistencyLoss",
    "PhotometricMaps",
    "ProjectionAdapter",
    "PYTORCH_RUNTIME",
    "Runtime",
    "TTAConfig",
    "TTAWrapper",
    "__version__",
    "auto_adapter",
    "cascade_proj_matrices",
    "compose_projection",
    "decompose_projection",
    "depth_metrics",
    "input_checks",
    "inverse_warp",
    "relative_pose",
    "set_input_checks",
]
