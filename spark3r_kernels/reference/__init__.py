"""PyTorch ground truth for every operator (``backend="torch"``); differentiable, any device."""

from .ablations import kv_merge_attention, kv_random_sampling_attention, uniform_reduction_attention
from .attention import (
    frame_stride_attention,
    frame_stride_attention_backward,
    kept_frames,
    original_sdpa,
    sdpa_fp32,
)
from .matching import cosine_matches, metric_from_q, quantize_metric
from .merge_unmerge import merge, merge_backward, unmerge, unmerge_backward
from .norm_rope import qk_prologue, rope2d, rope_inv_freq

__all__ = [
    "cosine_matches",
    "frame_stride_attention",
    "frame_stride_attention_backward",
    "kept_frames",
    "kv_merge_attention",
    "kv_random_sampling_attention",
    "merge",
    "merge_backward",
    "metric_from_q",
    "original_sdpa",
    "qk_prologue",
    "quantize_metric",
    "rope2d",
    "rope_inv_freq",
    "sdpa_fp32",
    "uniform_reduction_attention",
    "unmerge",
    "unmerge_backward",
]
