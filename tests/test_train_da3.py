"""Training through the reduction on a real Depth-Anything-3 network (DA3-Small, random weights, CPU-sized).

``model.train()``, autograd on: the accelerated global layers must pass gradients to every parameter the loss
depends on (the same set as without acceleration); ``sk.accelerate(..., backend="triton")`` (Triton forward and
backward kernels, under the interpreter on CPU) must give the gradients of the differentiable reference path;
activation checkpointing must recompute what the forward computed.
"""

from __future__ import annotations

import os

import pytest
import torch
from helpers import build_da3_small, gradient_frames, rel_error

import spark3r_kernels as sk
from spark3r_kernels.integrations.dispatcher import REFERENCE_GRAD

pytest.importorskip("depth_anything_3", reason="install with .ci/install_models.sh")

NUM_FRAMES, IMAGE_HW = 4, (56, 70)  # 4 x 5 patches + 1 camera token: P = 21
PRESET = sk.Preset(4, high=(1, 2))


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    return build_da3_small().train()


@pytest.fixture(scope="module")
def images() -> torch.Tensor:
    return gradient_frames(NUM_FRAMES, IMAGE_HW)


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
    assert model.training  # accelerate leaves the mode alone
    # On CPU "auto" trains through the reference: the asym path (never the original SDPA), counted as such.
    assert handle.stats.total_asym == 4 and handle.stats.fallbacks == {REFERENCE_GRAD: 4}
    assert set(grads) == set(baseline)
    assert all(torch.isfinite(g).all() for g in grads.values())
    # The reduction changes the function, so the gradients differ, but not wildly on a random network.
    qkv = "backbone.pretrained.blocks.5.attn.qkv.weight"
    assert not torch.equal(grads[qkv], baseline[qkv])
    assert rel_error(grads[qkv], baseline[qkv]) < 1.0


def test_fused_backend_gives_the_reference_gradients(device, images):
    if device.type != "cuda" and os.environ.get("TRITON_INTERPRET", "0") in ("", "0"):
        pytest.skip("the fused kernels need a GPU or the Triton interpreter")
    pytest.importorskip("triton")
    model = build_da3_small().train().to(device)
    # The interpreter runs one program at a time: 3 frames of 3 x 4 patches on the CPU.
    images = images.to(device) if device.type == "cuda" else images[:, :3, :, :42, :56]
    with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2, backend="torch") as handle:
        expected = _grads(model, images)
        expected_again = _grads(model, images)
    assert handle.stats.total_asym == 2 * 4 and not handle.stats.fallbacks
    with sk.accelerate(model, preset=PRESET, adapter="da3", r_q=2, r_kv=2, backend="triton") as handle:
        got = _grads(model, images)
    assert handle.stats.total_asym == 4 and not handle.stats.fallbacks
    assert set(got) == set(expected)
    # fp32 both ways (3xTF32 dots on the GPU): per-parameter relative error of the whole network's gradient,
    # against the reference path's own run-to-run difference (the 2x rule). On the GPU that path is not
    # deterministic (cuDNN's convolution and SDPA backward kernels sum in varying order): two identical runs
    # differ by up to ~3e-3 in the DPT head's weights and the small q/k-norm gradients. On the CPU it is
    # deterministic and the bound is 1e-3.
    nonzero = [n for n in expected if expected[n].abs().max() > 0]
    noise = max(rel_error(expected_again[n], expected[n]) for n in nonzero)
    worst = max(rel_error(got[n], expected[n]) for n in nonzero)
    assert worst < max(1e-3, 2 * noise), (worst, noise)


def _checkpoint_blocks(model, monkeypatch) -> None:
    """Wrap every ViT block's forward in ``torch.utils.checkpoint`` (non-reentrant), as training scripts do."""
    for block in model.backbone.pretrained.blocks:

        def forward(*args, _orig=block.forward, **kwargs):
            return torch.utils.checkpoint.checkpoint(_orig, *args, use_reentrant=False, **kwargs)

        monkeypatch.setattr(block, "forward", forward)


@pytest.mark.parametrize("reuse_plan", [1, 2])
def test_activation_checkpointing_recomputes_the_reduced_attention(model, images, monkeypatch, reuse_plan):
    """The recomputation during the backward runs outside the model's forward: the handle reuses the layer's
    context and plans, so it recomputes the asym path (a block recomputed as plain SDPA would save other tensors,
    which checkpointing reports as an error, or silently give other gradients)."""
    opts = {"preset": PRESET, "adapter": "da3", "r_q": 2, "r_kv": 2, "reuse_plan": reuse_plan}
    with sk.accelerate(model, **opts) as handle:
        expected = _grads(model, images)
    _checkpoint_blocks(model, monkeypatch)
    with sk.accelerate(model, **opts) as handle:
        got = _grads(model, images)
    assert handle.stats.recomputed == 4
    assert handle.stats.total_asym == 8  # 4 in the forward, 4 recomputed
    assert set(got) == set(expected)
    for name, g in expected.items():
        torch.testing.assert_close(got[name], g, rtol=1e-5, atol=1e-6, msg=name)


def test_finetune_example_runs_steps_under_low_memory(monkeypatch, capsys):
    # The example's CPU run: DA3-Small, the reduction on (the reference backend's differentiable path),
    # checkpointed blocks, the head by chunks of 8 frames recomputed in the backward; the loss goes down and
    # every global layer runs reduced in each of the 3 steps' forward and its checkpoint recomputation.
    import runpy
    import sys
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "python" / "examples" / "finetune_da3.py"
    argv = ["--frames", "16", "--steps", "3", "--checkpoint", "--low-memory", "--frames-per-chunk", "8"]
    monkeypatch.setattr(sys, "argv", [str(example), *argv])
    runpy.run_path(str(example), run_name="__main__")
    text = capsys.readouterr().out
    assert "decreasing" in text and "NOT decreasing" not in text, text
    assert "asym calls per layer {0: 6, 1: 6, 2: 6, 3: 6}, skipped {}, recomputed 12" in text, text
