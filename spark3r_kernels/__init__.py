"""spark3r_kernels: Spark3R asymmetric token reduction for global attention of 3D reconstruction models.

``asym_sdpa(q, k, v, num_frames=S)`` replaces ``F.scaled_dot_product_attention`` in a global-attention
layer: queries are merged inside groups of frames, keys/values are pruned to every ``r_kv``-th frame.
"""

from . import distributed
from .api import asym_sdpa, frame_stride_attention, merge, plan_merge, quantize_metric, unmerge
from .integrations import AccelerationHandle, accelerate
from .plan import MergeLayout, MergePlan
from .schedule import PRESETS, Preset, get_preset, layer_r_kv, reduction_factors

__version__ = "0.1.0"

__all__ = [
    "PRESETS",
    "AccelerationHandle",
    "MergeLayout",
    "MergePlan",
    "Preset",
    "__version__",
    "accelerate",
    "asym_sdpa",
    "distributed",
    "frame_stride_attention",
    "get_preset",
    "layer_r_kv",
    "merge",
    "plan_merge",
    "quantize_metric",
    "reduction_factors",
    "unmerge",
]
