"""Fused q/k prologue for accelerated models: one kernel between the qkv Linear and the attention.

Depth-Anything-3 and VGGT run, in every attention module, ``qkv`` Linear -> per-head LayerNorm of q and k
(fp32 under CUDA autocast) -> 2-D RoPE (``RotaryPositionEmbedding2D``, a dozen fp32 elementwise passes and a
host sync) -> SDPA, which casts q and k back to bf16. At 1,000 frames that prologue costs about as much as the
reduced attention itself. While installed, :class:`FusedPrologue` runs those modules' forward as: the module's
own ``qkv`` Linear, ``spark3r::qk_prologue`` (LayerNorm and RoPE in fp32 registers, q and k written once in the
attention's dtype), ``scaled_dot_product_attention`` looked up at call time (so the accelerated dispatcher
takes global layers to ``asym_sdpa``, and frame attention goes to torch's own SDPA), then the module's own
``proj`` and ``proj_drop``.

A global layer that runs reduced (``r_q > 1`` or ``r_kv > 1`` for this input, as the handle resolves them) does
only the work the reduction reads: q is projected for every token, but K and V only for the kept frames' tokens
(``spark3r::norm_rope`` normalises and rotates each at its own tokens' positions), the attention runs over those
compact K/V (the frame-stride attention's key set, in its order), and ``proj`` runs on the merged rows before
they are copied back to their tokens (a Linear maps each row alone, so it commutes with the copy). At DA3-Giant's
1,000 frames (``r_kv = 25``, ``r_q = 4``) that skips about 96% of the K/V GEMM and 3/4 of the ``proj`` GEMM.
This is part of the fused forward, not an option: the output is the same up to the rounding of GEMMs of other
shapes (``FusedPrologue.reduced_projections = False`` runs the full projections, for comparisons). It needs a
plain ``nn.Linear`` ``qkv`` and ``proj`` (no subclass, no hooks: they would see other rows) and a handle that
computes the attention itself (an overridden :meth:`AccelerationHandle.compute`, e.g. frame-parallel, sees the
full K/V as before).

The same math, to fp32 rounding: a module is fused only when its class's ``forward`` and its RoPE's methods are
the ones mirrored here (checked on their syntax trees, so formatting and comments do not matter; see
:data:`MIRRORED_FORWARDS`), its norms are ``nn.LayerNorm`` over the head dim or ``nn.Identity``, and a call is
fused only when the model's own forward would compute the RoPE in fp32 (LayerNorm under CUDA autocast, or an
fp32 model): where the model rounds q/k to half precision before its RoPE, that call runs the original forward.
Every other call runs the original forward too, counted by reason in :class:`PrologueStats`: autograd needs the
result (training, or inputs/parameters that require grad), an ``attn_mask``, attention dropout in training,
``fused_attn=False``, a device the Triton kernel does not run, positions of another shape or dtype. The kernel
runs CUDA tensors; CPU tensors only under ``TRITON_INTERPRET=1`` and when the option was given explicitly (for
tests: the interpreter is slow). A module whose parameters are on another device when the prologue is installed
keeps its own forward (move the model to the GPU before ``accelerate``).

Which models: DA3 and VGGT (their ``Attention`` classes; VGGT's ``RotaryPositionEmbedding2D`` is DA3's, same
syntax tree), and pi3 (``FlashAttentionRope`` with its pure-PyTorch ``RoPE2D``): pi3 casts q and k to v's dtype
between the norm and its RoPE, which then runs in that dtype (bf16 under autocast), so for pi3 the kernel rounds
where pi3 rounds (``rope_in_out_dtype``: the norm's result, the angles, cos/sin, every product and sum) and
half-precision calls fuse as well. pi3 built with its compiled ``cuRoPE2D`` has another RoPE class and keeps
its own forward. VGGT-Omega's ``SelfAttention``: its global layers (``rope=None``) run only the q/k LayerNorm,
which is fused (its masked-bias qkv Linear projects the reduced layers' kept frames through its effective bias);
its frame layers apply DINOv3 RoPE from sin/cos tables to the patch tokens only, not this computation, so
those calls keep the original forward.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import inspect
import textwrap
from collections import Counter
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from .. import ops
from ..problem import autocast_dtype, autocast_enabled
from ..triton._interpreter import interpreting

__all__ = ["MIRRORED_FORWARDS", "FusedPrologue", "PrologueStats", "check_option", "install", "source_digest"]

# Syntax-tree digests (see :func:`source_digest`) of the attention forwards this module mirrors, with their
# arguments. DA3: depth-anything-3 0.1.1 ``depth_anything_3.model.dinov2.layers.attention.Attention``; VGGT:
# ``vggt.layers.attention.Attention`` (which applies its RoPE whenever it has one: a call without positions
# runs the original, which fails as it would); pi3: ``pi3.models.layers.attention.FlashAttentionRope`` (its
# positions are ``xpos``, its unused mask ``attn_bias``; like VGGT it calls its RoPE whenever it has one);
# VGGT-Omega: ``vggt_omega.models.layers.attention.SelfAttention`` with its ``compute_attention`` (q/k
# LayerNorm; RoPE only from sin/cos tables passed as ``rope``, which its global layers do not get).
MIRRORED_FORWARDS: dict[str, tuple[str, tuple[str, ...], bool]] = {
    # digest: (family, parameters after self, RoPE needs positions to apply)
    "da69e745957b04b5": ("da3", ("x", "pos", "attn_mask"), True),
    "afb7cedd5a527fb3": ("vggt", ("x", "pos"), False),
    "c7299a6d51a2ca85": ("pi3", ("x", "attn_bias", "xpos"), False),
    "abb049c5000de79a": ("vggt_omega", ("x", "attn_bias", "rope"), False),
}
# Other methods a mirrored forward calls, by family: their syntax trees must match too.
_MIRRORED_HELPERS = {"vggt_omega": {"compute_attention": "65a85011f229fcc3"}}
# ``forward`` of Linear subclasses mirrored as a weight and an effective bias: VGGT-Omega's ``LinearKMaskedBias``
# (``F.linear(x, weight, bias * bias_mask)``).
_MASKED_BIAS_LINEAR = "eeef21de498ef0bd"
# The 2-D RoPE modules mirrored, by the attribute holding their frequency base: ``RotaryPositionEmbedding2D`` of
# DA3 and VGGT (identical syntax trees; the math of reference.rope2d in fp32), and pi3's ``RoPE2D`` (the same
# formula and table, run in the dtype of the tokens it gets: pi3 casts q/k to v's dtype first).
_MIRRORED_ROPES = {
    "base_frequency": {
        "forward": "b908dc3699aada51",
        "_apply_1d_rope": "821af2d1d024a9df",
        "_rotate_features": "79a6323f8bb312cd",
        "_compute_frequency_components": "98425490ac9f1d38",
    },
    "base": {
        "forward": "5b5c1ccbaee6b40f",
        "apply_rope1d": "23e6c5e6b23f9503",
        "get_cos_sin": "88a187bd9befd760",
        "rotate_half": "78ca6eb7aa85229e",
    },
}
# Families whose forward casts the normalised q/k to v's dtype before the RoPE (``q_norm(q).to(v.dtype)``):
# the kernel rounds where they round (``rope_in_out_dtype``), so half-precision calls fuse too.
_ROPE_IN_OUT_DTYPE = frozenset({"pi3"})
_DIGESTS: dict[object, str | None] = {}


def source_digest(fn) -> str | None:
    """16 hex digits of the syntax tree of ``fn``'s source without docstrings (``None`` when it has no source):
    formatting and comments do not change it, any change to the code does."""
    key = getattr(fn, "__code__", fn)
    if key in _DIGESTS:
        return _DIGESTS[key]
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
    except (OSError, TypeError, SyntaxError):
        digest = None
    else:
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) or not body:
                continue
            first = body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                node.body = body[1:] or [ast.Pass()]
        digest = hashlib.sha256(_canonical_dump(tree).encode()).hexdigest()[:16]
    _DIGESTS[key] = digest
    return digest


def _canonical_dump(node: object) -> str:
    """``ast.dump`` without what differs between Python versions for the same code: each version adds fields
    (3.12 ``type_params``) and 3.13 omits empty ones, so fields that are ``None`` or empty are left out here."""
    if isinstance(node, ast.AST):
        fields = []
        for name in node._fields:
            value = getattr(node, name, None)
            if value is None or (isinstance(value, list) and not value):
                continue
            fields.append(f"{name}={_canonical_dump(value)}")
        return f"{type(node).__name__}({', '.join(fields)})"
    if isinstance(node, list):
        return f"[{', '.join(_canonical_dump(item) for item in node)}]"
    return repr(node)


# ----------------------------------------------------------------------------- option and stats
def check_option(value: object) -> bool | str | None:
    """The ``fused_prologue`` option: ``None`` (the adapter's default), ``True`` (global-attention modules),
    ``"all"`` (global and frame attention), ``False`` (off). Anything else is a ``ValueError``."""
    if value is None or isinstance(value, bool) or value == "all":
        return value
    raise ValueError(f"fused_prologue must be True, False, 'all' or None (the model's default), got {value!r}")


@dataclass
class PrologueStats:
    """Calls of the modules a :class:`FusedPrologue` holds (host integers: counting never syncs the GPU).

    Attributes
    ----------
    fused : Counter[int]
        Global-attention layer -> calls that ran the fused prologue.
    frame_fused : Counter[int]
        Frame-attention block (its key in ``layout.frame_attention``) -> fused calls.
    fallbacks : Counter[str]
        Reason -> calls that ran the module's original forward (e.g. ``"requires grad"``, ``"attn_mask"``).
    reduced : Counter[int]
        Global-attention layer -> fused calls (counted in ``fused`` too) that ran reduced inside the module: K/V
        projected for the kept frames only and ``proj`` on the merged rows (see :class:`FusedPrologue`).
    """

    fused: Counter = field(default_factory=Counter)
    frame_fused: Counter = field(default_factory=Counter)
    fallbacks: Counter = field(default_factory=Counter)
    reduced: Counter = field(default_factory=Counter)

    @property
    def total_fused(self) -> int:
        return sum(self.fused.values()) + sum(self.frame_fused.values())

    @property
    def total_fallbacks(self) -> int:
        return sum(self.fallbacks.values())

    def reset(self) -> None:
        self.fused.clear()
        self.frame_fused.clear()
        self.fallbacks.clear()
        self.reduced.clear()


# ----------------------------------------------------------------------------- what a module must be
@dataclass(frozen=True)
class _Spec:
    params: tuple[str, ...]  # the forward's parameters after self
    rope_needs_pos: bool  # DA3 skips its RoPE without positions; VGGT calls it anyway
    q_norm: bool  # LayerNorm (True) or Identity (False)
    k_norm: bool
    rope_base_attr: str | None = None  # the RoPE's frequency-base attribute (None: no RoPE)
    rope_in_out_dtype: bool = False  # q/k cast to the attention's dtype after the norm, RoPE in it (pi3)

    @property
    def pos_param(self) -> str:
        return "xpos" if "xpos" in self.params else "pos"

    @property
    def mask_param(self) -> str:
        return "attn_bias" if "attn_bias" in self.params else "attn_mask"


def _norm_kind(norm: nn.Module, head_dim: int) -> bool | str:
    """True for a LayerNorm over the head dim, False for Identity, else why it cannot be fused."""
    if type(norm) is nn.Identity:
        return False
    if type(norm) is nn.LayerNorm and tuple(norm.normalized_shape) == (head_dim,):
        return True
    return f"q/k norm {type(norm).__name__} (only nn.LayerNorm over the head dim or nn.Identity)"


def _rope_base_attr(rope: nn.Module) -> str | None:
    """The frequency-base attribute of a mirrored RoPE module (see ``_MIRRORED_ROPES``), else ``None``."""
    for attr, digests in _MIRRORED_ROPES.items():
        base = getattr(rope, attr, None)
        if isinstance(base, bool) or not isinstance(base, (int, float)):
            continue
        if all(source_digest(getattr(type(rope), name, None)) == d for name, d in digests.items()):
            return attr
    return None


def module_spec(module: nn.Module) -> _Spec | str:
    """How to fuse ``module``'s prologue, or why it cannot be (the reason is shown in ``not_fused``)."""
    cls = type(module)
    if "forward" in vars(module):
        return "forward already replaced on the instance"
    mirrored = MIRRORED_FORWARDS.get(source_digest(cls.forward))
    if mirrored is None:
        return f"{cls.__module__}.{cls.__qualname__}.forward is not a mirrored attention forward"
    family, params, rope_needs_pos = mirrored
    for name, digest in _MIRRORED_HELPERS.get(family, {}).items():
        if source_digest(getattr(cls, name, None)) != digest:
            return f"{cls.__module__}.{cls.__qualname__}.{name} is not the mirrored one"
    num_heads = getattr(module, "num_heads", None)
    qkv, proj = getattr(module, "qkv", None), getattr(module, "proj", None)
    if not isinstance(num_heads, int) or not isinstance(qkv, nn.Linear) or not isinstance(proj, nn.Module):
        return "no num_heads / qkv Linear / proj"
    if qkv.in_features % num_heads or qkv.out_features != 3 * qkv.in_features:
        return f"qkv Linear {qkv.in_features} -> {qkv.out_features} is not a packed projection over {num_heads} heads"
    head_dim = qkv.in_features // num_heads
    kinds = [_norm_kind(getattr(module, name, None), head_dim) for name in ("q_norm", "k_norm")]
    for kind in kinds:
        if isinstance(kind, str):
            return kind
    rope = getattr(module, "rope", None)
    base_attr = None if rope is None else _rope_base_attr(rope)
    if rope is not None and base_attr is None:
        return f"RoPE {type(rope).__name__} is not a mirrored 2-D RoPE (DA3/VGGT RotaryPositionEmbedding2D, pi3 RoPE2D)"
    if not any(kinds) and rope is None:
        return "no q/k norm and no RoPE: nothing to fuse"
    if head_dim % 4:
        return f"head dim {head_dim} is not a multiple of 4"
    if not isinstance(getattr(module, "attn_drop", None), nn.Dropout):
        return "attn_drop is not an nn.Dropout"
    return _Spec(params, rope_needs_pos, kinds[0], kinds[1], base_attr, family in _ROPE_IN_OUT_DTYPE)


def _unhooked(module: nn.Module) -> bool:
    """Neither hooks nor a forward of its own on the instance: calling it runs its class's forward alone."""
    return not module._forward_hooks and not module._forward_pre_hooks and "forward" not in vars(module)


def _plain_linear(module: nn.Module) -> bool:
    """An ``nn.Linear`` itself (not a subclass, e.g. a parametrized or quantized one), :func:`_unhooked`: its
    forward is ``F.linear(x, weight, bias)`` of each row alone, so the reduced forward may call it on fewer rows
    (``proj``) or apply its weight's slices itself (``qkv``)."""
    return type(module) is nn.Linear and _unhooked(module)


def _linear_parts(module: nn.Module) -> tuple[torch.Tensor, torch.Tensor | None] | None:
    """``(weight, bias)`` such that the module computes ``F.linear(x, weight, bias)`` of each row alone: a plain
    ``nn.Linear`` (:func:`_plain_linear`), or VGGT-Omega's ``LinearKMaskedBias`` (bias times its mask), unhooked;
    ``None`` for anything else."""
    if not (isinstance(module, nn.Linear) and _unhooked(module)):
        return None
    if type(module) is nn.Linear:
        return module.weight, module.bias
    if source_digest(type(module).forward) == _MASKED_BIAS_LINEAR:
        bias = None if module.bias is None else module.bias * module.bias_mask.to(module.bias.dtype)
        return module.weight, bias
    return None


def _kernel_unavailable() -> str | None:
    if importlib.util.find_spec("triton") is None:
        return "Triton is not installed"
    return None


# ----------------------------------------------------------------------------- the fused forward
class _Override:
    """The fused forward of one module, installed as the instance's ``forward``; shared by every
    :class:`FusedPrologue` holding the module (the most recent one counts the calls)."""

    ATTR = "_spark3r_prologue"

    def __init__(self, module: nn.Module, spec: _Spec) -> None:
        self.module = module
        self.spec = spec
        self.original = type(module).forward.__get__(module)
        self.owners: list[tuple[FusedPrologue, str, int]] = []
        self.params = list(module.parameters())

    def install(self) -> None:
        setattr(self.module, self.ATTR, self)
        self.module.forward = self.forward

    def uninstall(self) -> None:
        d = vars(self.module)
        if d.get(self.ATTR) is self:
            del d[self.ATTR]
        if d.get("forward") == self.forward:
            del d["forward"]

    def _bind(self, args: tuple, kwargs: dict) -> dict | None:
        names = self.spec.params
        if len(args) > len(names) or any(k not in names for k in kwargs):
            return None
        bound = dict(zip(names, args, strict=False))
        for k, v in kwargs.items():
            if k in bound:
                return None
            bound[k] = v
        return bound if "x" in bound else None

    def _fallback_reason(self, bound: dict | None, owner: FusedPrologue) -> str | None:
        if bound is None:
            return "unexpected arguments"
        m, x = self.module, bound["x"]
        if not isinstance(x, torch.Tensor) or x.dim() != 3:
            return "x is not a (B, N, C) tensor"
        if bound.get(self.spec.mask_param) is not None:
            return self.spec.mask_param
        if not getattr(m, "fused_attn", True):
            return "fused_attn=False"
        if m.training and m.attn_drop.p > 0:
            return "attention dropout in training"
        if "rope" in self.spec.params and bound.get("rope") is not None:
            return "RoPE from sin/cos tables (VGGT-Omega's frame attention)"
        if torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in self.params)):
            return "requires grad"
        device = x.device
        if device.type != "cuda" and not (device.type == "cpu" and owner.cpu_ok):
            return f"device {device.type} (the kernel runs CUDA; CPU under TRITON_INTERPRET=1 when asked for)"
        if getattr(m, "rope", None) is None:
            return None
        pos = bound.get(self.spec.pos_param)
        if pos is None:
            # DA3 skips its RoPE without positions (fused: no rotation); VGGT calls it anyway: the original decides.
            return "RoPE without positions" if not self.spec.rope_needs_pos else None
        B, N = x.shape[:2]
        if not isinstance(pos, torch.Tensor) or tuple(pos.shape) not in ((B, N, 2), (1, N, 2)):
            return "positions not (B, N, 2)"
        if pos.dtype not in (torch.int32, torch.int64) or pos.device != device:
            return "positions not int32/int64 on the input's device"
        # The model computes its RoPE in q/k's dtype after the norm: fp32 for an fp32 model, or a LayerNorm under
        # CUDA autocast (which runs layer_norm in fp32). In half precision it rounds at every step: not fused,
        # unless the kernel rounds there too (pi3 casts q/k to v's dtype before its RoPE, always).
        qkv_dtype = autocast_dtype(device.type, x.dtype)
        if qkv_dtype != torch.float32 and not self.spec.rope_in_out_dtype:
            ln_fp32 = device.type == "cuda" and autocast_enabled("cuda")
            if not (ln_fp32 and self.spec.q_norm and self.spec.k_norm):
                return "the model's RoPE runs in half precision"
        return None

    def forward(self, *args, **kwargs):
        owner, kind, key = self.owners[-1]
        bound = self._bind(args, kwargs)
        reason = self._fallback_reason(bound, owner)
        if reason is not None:
            owner.stats.fallbacks[reason] += 1
            return self.original(*args, **kwargs)
        (owner.stats.fused if kind == "global" else owner.stats.frame_fused)[key] += 1
        x, pos = bound["x"], bound.get(self.spec.pos_param)
        if kind == "global" and owner.reduced_projections:
            reduced = self._reduced_call(owner, x)
            if reduced is not None:
                out = self._reduced(x, pos, *reduced)
                owner.stats.reduced[key] += 1
                return out
        return self._fused(x, pos)

    def _norm_args(self, which: str) -> tuple:
        norm = getattr(self.module, f"{which}_norm")
        if not (self.spec.q_norm if which == "q" else self.spec.k_norm):
            return None, None, None
        return norm.weight, norm.bias, norm.eps

    def _rope_args(self, pos: torch.Tensor | None) -> tuple:
        rope = getattr(self.module, "rope", None)
        if rope is None or pos is None:
            return None, None
        return pos, float(getattr(rope, self.spec.rope_base_attr))

    def _fused(self, x: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        m, spec = self.module, self.spec
        B, N, C = x.shape
        H = m.num_heads
        qkv = m.qkv(x).reshape(B, N, 3, H, C // H)
        q, k = ops.qk_prologue(
            qkv,
            *self._norm_args("q"),
            *self._norm_args("k"),
            *self._rope_args(pos),
            autocast_dtype(x.device.type, qkv.dtype),
            "triton",
            spec.rope_in_out_dtype,
        )
        v = qkv[:, :, 2].transpose(1, 2)
        dropout_p = m.attn_drop.p if m.training else 0.0
        # Looked up now, not imported: while an accelerated model runs, the dispatcher owns this symbol.
        sdpa = torch.nn.functional.scaled_dot_product_attention
        if "attn_mask" in spec.params:
            out = sdpa(q, k, v, dropout_p=dropout_p, attn_mask=None)
        else:
            out = sdpa(q, k, v, dropout_p=dropout_p)
        out = out.transpose(1, 2).reshape(B, N, C)
        return m.proj_drop(m.proj(out))

    # -- a reduced global layer: only what the reduction reads
    def _reduced_call(self, owner: FusedPrologue, x: torch.Tensor) -> tuple | None:
        """``(ctx, r_q, r_kv)`` when this call can run :meth:`_reduced`, else ``None`` (today's fused forward)."""
        find = getattr(owner.handle, "reduced_call", None)
        m = self.module
        if find is None or _linear_parts(m.qkv) is None or not _plain_linear(m.proj):
            return None
        if m.proj.in_features != x.shape[-1] or x.numel() == 0:  # no tokens: SDPA's own behaviour, as dispatched
            return None
        return find(m, x.shape[1])

    def _reduced(self, x: torch.Tensor, pos: torch.Tensor | None, ctx, r_q: int, r_kv: int) -> torch.Tensor:
        """The module's forward for a global layer that runs reduced, computing only what the reduction reads
        (the same function as :meth:`_fused` up to the rounding of the GEMMs' other shapes):

        - with ``r_kv > 1``, K and V are projected for the kept frames' tokens only (``x[:, kept frames]``
          times the K/V rows of the qkv weight), and only they get the k LayerNorm and RoPE (at their own
          positions): a pruned frame's K/V never reach an output (docs/spec.md, section 3b), so they are not
          computed; attention then runs over those compact K/V with ``r_kv = 1``, which is the frame-stride
          attention's key set in its order;
        - ``proj`` (a Linear: each row on its own) runs on the ``M`` merged rows before they are copied back to
          their tokens: ``proj(unmerge(y)) == unmerge(proj(y))``, and ``M`` is about ``N / r_q``.
        """
        m = self.module
        B, N, C = x.shape
        H = m.num_heads
        D = C // H
        S, P = ctx.num_frames, ctx.tokens_per_frame
        if r_kv == 1:
            qkv = m.qkv(x).reshape(B, N, 3, H, D)
            out_dtype = autocast_dtype(x.device.type, qkv.dtype)
            q, k = ops.qk_prologue(
                qkv,
                *self._norm_args("q"),
                *self._norm_args("k"),
                *self._rope_args(pos),
                out_dtype,
                "triton",
                self.spec.rope_in_out_dtype,
            )
            v = qkv[:, :, 2].transpose(1, 2)
        else:
            w, b = _linear_parts(m.qkv)
            q_lin = F.linear(x, w[:C], None if b is None else b[:C]).view(B, N, H, D)
            x_kept = x.unflatten(1, (S, P))[:, ::r_kv].flatten(1, 2)
            kv = F.linear(x_kept, w[C:], None if b is None else b[C:]).unflatten(-1, (2, H, D))
            out_dtype = autocast_dtype(x.device.type, q_lin.dtype)
            pos_q, base = self._rope_args(pos)
            pos_k = None if pos_q is None else pos_q.unflatten(1, (S, P))[:, ::r_kv].flatten(1, 2)
            half = self.spec.rope_in_out_dtype
            q = ops.norm_rope(q_lin, *self._norm_args("q"), pos_q, base, out_dtype, "triton", half)
            k = ops.norm_rope(kv[:, :, 0], *self._norm_args("k"), pos_k, base, out_dtype, "triton", half)
            v = kv[:, :, 1].transpose(1, 2)
        out = ctx.handle.compute_projected(ctx, q, k, v, m.proj, r_q=r_q, r_kv=r_kv)
        return m.proj_drop(out)


# ----------------------------------------------------------------------------- the handle's part
class FusedPrologue:
    """The fused q/k prologue on the attention modules of one :class:`AccelerationHandle`.

    Attributes
    ----------
    stats : PrologueStats
        Fused calls per layer and fallbacks per reason.
    fused_modules : dict[str, nn.Module]
        ``"global <layer>"`` / ``"frame <block>"`` -> each module whose forward is fused.
    not_fused : dict[str, str]
        The same keys -> why a module keeps its own forward (checked once, when installed).
    reduced_projections : bool
        ``True`` (the default): a fused global layer that runs reduced (``r_q > 1`` or ``r_kv > 1``, through the
        handle's own attention) projects K and V for the kept frames only and applies ``proj`` to the merged
        rows before they are copied back to their tokens (``stats.reduced`` counts those calls); the output is
        the same up to the GEMMs' rounding. ``False`` runs every layer's full qkv and proj (for comparisons).
    """

    def __init__(
        self, handle, *, frame_attention: bool = False, stats: PrologueStats | None = None, cpu: bool = True
    ) -> None:
        self.stats = PrologueStats() if stats is None else stats
        self.handle = handle
        # Reduced global layers run reduced inside the module (see the class docstring). Not an option of
        # accelerate(): it computes the same function up to the GEMMs' rounding, only less of it, so there is
        # nothing to choose; this switch exists to time and test the two paths against each other.
        self.reduced_projections = True
        # CPU tensors run the kernel in Triton's interpreter: for tests, and only when asked for explicitly (a
        # model's default would make every CPU forward of an accelerated model slow under TRITON_INTERPRET=1).
        self.cpu_ok = cpu and interpreting()
        self.fused_modules: dict[str, nn.Module] = {}
        self.not_fused: dict[str, str] = {}
        self._overrides: list[_Override] = []
        layout = handle.layout
        modules = [("global", layer, m) for layer, m in sorted(layout.attention.items())]
        if frame_attention:
            modules += [("frame", i, m) for i, m in sorted(layout.frame_attention.items())]
        blocked = _kernel_unavailable()
        if blocked is None and handle.settings.backend == "torch":
            blocked = "backend='torch' (the fused prologue is a Triton kernel)"
        for kind, key, module in modules:
            name = f"{kind} {key}"
            # Where no call can run the kernel, the module keeps its own forward: an extra frame in every call
            # would only add graph-break records under torch.compile.
            reason = blocked or self._device_reason(module)
            if reason is not None:
                self.not_fused[name] = reason
                continue
            override = getattr(module, _Override.ATTR, None)
            if override is None:
                spec = module_spec(module)
                if isinstance(spec, str):
                    self.not_fused[name] = spec
                    continue
                override = _Override(module, spec)
                override.install()
            override.owners.append((self, kind, key))
            self._overrides.append(override)
            self.fused_modules[name] = module

    def _device_reason(self, module: nn.Module) -> str | None:
        param = next(module.parameters(), None)
        kind = "cpu" if param is None else param.device.type
        if kind == "cuda" or (kind == "cpu" and self.cpu_ok):
            return None
        return f"parameters on {kind} (the kernel runs CUDA tensors: move the model there before accelerate())"

    def remove(self) -> None:
        """Give every module back its own forward (idempotent; other holders of a module keep theirs)."""
        while self._overrides:
            override = self._overrides.pop()
            override.owners[:] = [o for o in override.owners if o[0] is not self]
            if not override.owners:
                override.uninstall()
        self.fused_modules.clear()

    def __repr__(self) -> str:
        return f"FusedPrologue({len(self.fused_modules)} modules fused, {len(self.not_fused)} not, {self.stats})"


def install(handle, option: bool | str | None = True, *, stats: PrologueStats | None = None) -> FusedPrologue | None:
    """Fuse the q/k prologue of ``handle``'s attention modules until the handle is removed.

    Parameters
    ----------
    handle : AccelerationHandle
        An active handle of :func:`spark3r_kernels.accelerate`; ``handle.remove()`` also removes the prologue.
    option : True, False, "all" or None
        ``True``: the global-attention modules the handle hooks; ``"all"``: also the model's frame-attention
        modules (they call torch's own SDPA on the fused q/k); ``False``: nothing; ``None``: the adapter's
        default (``handle.layout.fused_prologue``: ``"all"`` for DA3, VGGT and pi3, ``True`` for VGGT-Omega), on CUDA
        tensors only (an explicit ``True``/``"all"`` also runs CPU tensors under ``TRITON_INTERPRET=1``, for
        tests).
    stats : PrologueStats, optional
        Where to count calls (default: a new one, ``.stats`` of the result).

    Returns
    -------
    FusedPrologue or None
        ``None`` when the option (or the adapter's default) is off.
    """
    option = check_option(option)
    explicit = option is not None
    if option is None:
        option = handle.layout.fused_prologue
    if not option:
        return None
    prologue = FusedPrologue(handle, frame_attention=option == "all", stats=stats, cpu=explicit)
    handle._hooks.append(prologue)  # handle.remove() calls prologue.remove()
    return prologue
