"""Training through the reduction on a real Depth-Anything-3 network (DA3-Small, random weights, CPU-sized).

``model.train()``, autograd on: the accelerated global layers must pass gradients to every parameter the loss
depends on (the same set as without acceleration), and the fused autograd path (Triton forward and backward
kernels, under the interpreter on CPU) must give the gradients of the differentiable reference path.
"""

from __future__ import annotations

import pytest
import torch
from helpers import build_da3_small, rel_error

import spark3r_kernels as sk
from spark3r_kernels.integrations import find_layout
from spark3r_kernels.integrations.dispatcher import make_settings

pytest.importorskip("depth_anything_3", reason="install with .ci/install_models.sh")

NUM_FRAMES, IMAGE_HW = 4, (56, 70)  # 4 x 5 patches + 1 camera token: P = 21
PRESET = sk.Preset(4, high=(1, 2))


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return build_da3_small().train()


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    gen = torch.Generator().manual_seed(1)
    base = torch.rand(1, 1, 3, *IMAGE_HW, generator=gen)
    shift = torch.linspace(0, 0.3, NUM_FRAMES).view(1, NUM_FRAMES, 1, 1, 1)
    return (base + shift * torch.linspace(0, 1, IMAGE_HW[1])).clamp(0, 1)


def _grads(model, images) -> dict[str, torch.Tensor]:
    model.zero_grad(set_to_none=True)
    out = model(images)
    loss = out["depth"].float().abs().mean() + out["depth_conf"].float().mean()
    loss.backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.fixture(scope="module")
def baseline(model, images) -> dict[str, torch.Tensor]:
    return _grads(model, images)


def test_reduction_in_train_mode_reaches_every_parameter(model, images, baseline):
    assert model.training
    with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2) as handle:
        grads = _grads(model, images)
    assert handle.stats.total_asym == 4 and handle.stats.total_fallbacks == 0
    assert set(grads) == set(baseline)
    assert all(torch.isfinite(g).all() for g in grads.values())
    # The reduction changes the function, so the gradients differ, but not wildly on a random network.
    qkv = "backbone.pretrained.blocks.5.attn.qkv.weight"
    assert not torch.equal(grads[qkv], baseline[qkv])
    assert rel_error(grads[qkv], baseline[qkv]) < 1.0


class _FusedTrainHandle(sk.AccelerationHandle):
    """The global layers run the fused differentiable path with the reference's plan."""

    def compute(self, ctx, q, k, v, *, r_q, r_kv, scale):
        from spark3r_kernels.autograd_fused import asym_sdpa_fused_train

        s = self.settings
        plan = sk.plan_merge(
            q,
            num_frames=ctx.num_frames,
            r_q=r_q,
            patch_hw=ctx.patch_hw,
            num_special=ctx.num_special,
            group_size=s.group_size,
            protect_first_frame=s.protect_first_frame,
            backend="torch",
        )
        return asym_sdpa_fused_train(q, k, v, plan, num_frames=ctx.num_frames, r_kv=r_kv, scale=scale)


def test_fused_autograd_path_gives_the_reference_gradients(device, images):
    pytest.importorskip("spark3r_kernels.triton.attention_backward")
    import os

    if device.type != "cuda" and os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
        pytest.skip("the fused kernels need a GPU or the Triton interpreter")
    model = build_da3_small().train().to(device)
    images = images.to(device)
    with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2, backend="torch") as handle:
        expected = _grads(model, images)
    assert handle.stats.total_asym == 4
    layout = find_layout(model, "da3")
    fused = _FusedTrainHandle(model, layout, make_settings(PRESET, {"r_q": 2, "r_kv": 2}, True))
    try:
        got = _grads(model, images)
    finally:
        fused.remove()
    assert fused.stats.total_asym == 4 and fused.stats.total_fallbacks == 0
    assert set(got) == set(expected)
    # fp32 both ways (3xTF32 dots on the GPU): per-parameter relative error of the whole network's gradient.
    worst = max(rel_error(got[n], expected[n]) for n in expected if expected[n].abs().max() > 0)
    assert worst < 1e-3, worst
