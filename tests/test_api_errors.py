"""Bad input gets a clear ValueError/TypeError naming the argument, the value and what is allowed."""

import pytest
import torch
import torch.nn.functional as F

import spark3r_kernels as sk


def qkv(B=1, H=2, S=4, P=5 + 9, D=8):
    gen = torch.Generator().manual_seed(0)
    return tuple(torch.randn(B, H, S * P, D, generator=gen) for _ in range(3))


Q, K, V = qkv()


def test_wrong_rank():
    with pytest.raises(ValueError, match=r"q must be \(B, H, N, D\), got a 3-D tensor of shape \(2, 56, 8\)"):
        sk.asym_sdpa(Q[0], K, V, num_frames=4)
    with pytest.raises(ValueError, match=r"metric_or_q must be \(B, N, C\) or \(B, H, N, D\), got a 2-D"):
        sk.plan_merge(Q[0, 0], num_frames=4, r_q=2)


def test_not_a_tensor():
    with pytest.raises(TypeError, match="k must be a torch.Tensor, got list"):
        sk.asym_sdpa(Q, [1], V, num_frames=4)


def test_bad_dtype():
    with pytest.raises(TypeError, match="q.dtype must be float32, float16, bfloat16 or float64, got torch.int64"):
        sk.asym_sdpa(Q.long(), K, V, num_frames=4)


def test_tokens_not_multiple_of_frames():
    with pytest.raises(ValueError, match=r"q has N=56 tokens, not a multiple of num_frames=3"):
        sk.asym_sdpa(Q, K, V, num_frames=3)
    with pytest.raises(ValueError, match=r"k has N=56 tokens, not a multiple of num_frames=5"):
        sk.frame_stride_attention(Q, K, V, num_frames=5, r_kv=2)


@pytest.mark.parametrize("bad", [0, -1])
def test_bad_num_frames(bad):
    with pytest.raises(ValueError, match=f"num_frames must be >= 1, got {bad}"):
        sk.asym_sdpa(Q, K, V, num_frames=bad)


def test_num_frames_type():
    with pytest.raises(TypeError, match="num_frames must be an int, got float"):
        sk.asym_sdpa(Q, K, V, num_frames=4.0)


def test_grid_does_not_fit_frame():
    with pytest.raises(ValueError, match=r"patch_hw=\(2, 4\) does not fit the frame: P = num_special \+ h\*w"):
        sk.asym_sdpa(Q, K, V, num_frames=4, r_q=2, patch_hw=(2, 4))


def test_non_square_grid_needs_patch_hw():
    with pytest.raises(ValueError, match=r"P - num_special = 14 - 2 = 12 is not a square; pass patch_hw"):
        sk.asym_sdpa(Q, K, V, num_frames=4, r_q=2, num_special=2)


def test_too_many_special_tokens():
    with pytest.raises(ValueError, match="num_special=20 is larger than the tokens per frame P=14"):
        sk.plan_merge(Q, num_frames=4, r_q=2, num_special=20)


def test_patch_hw_type():
    with pytest.raises(TypeError, match="patch_hw must be a pair of ints"):
        sk.plan_merge(Q, num_frames=4, r_q=2, patch_hw=(3.0, 3.0))


@pytest.mark.parametrize("name", ["r_q", "r_kv"])
@pytest.mark.parametrize("bad", [0, 0.5, 2.5, -4])
def test_bad_reduction_factors(name, bad):
    with pytest.raises(ValueError, match=f"{name} must be an integer >= 1, got {bad}"):
        sk.asym_sdpa(Q, K, V, num_frames=4, **{name: bad})


def test_integral_float_factor_accepted():
    out = sk.asym_sdpa(Q, K, V, num_frames=4, r_q=2.0, r_kv=2.0)
    torch.testing.assert_close(out, sk.asym_sdpa(Q, K, V, num_frames=4, r_q=2, r_kv=2))


def test_mismatched_shapes():
    with pytest.raises(ValueError, match=r"k and v must have the same shape"):
        sk.asym_sdpa(Q, K, V[:, :, :28], num_frames=4)
    with pytest.raises(ValueError, match=r"q and k must have the same number of tokens N, got q: 28, k: 56"):
        sk.asym_sdpa(Q[:, :, :28], K, V, num_frames=4)


def test_mismatched_heads_batch_head_dim():
    with pytest.raises(ValueError, match=r"q and k disagree in heads.*grouped-query attention is not supported"):
        sk.asym_sdpa(Q[:, :1], K, V, num_frames=4)
    with pytest.raises(ValueError, match=r"q and k disagree in batch"):
        sk.asym_sdpa(Q.expand(2, -1, -1, -1), K, V, num_frames=4)
    with pytest.raises(ValueError, match=r"q and k disagree in head dim"):
        sk.frame_stride_attention(Q[..., :4], K, V, num_frames=4, r_kv=1)


def test_mismatched_devices():
    with pytest.raises(ValueError, match=r"tensors must be on one device, got q: cpu, k: meta, v: cpu"):
        sk.asym_sdpa(Q, K.to("meta"), V, num_frames=4)


def test_unknown_preset_and_layer_range():
    with pytest.raises(ValueError, match=r"unknown preset='mast3r'; allowed: \['da3', 'pi3', 'vggt', 'vggt_omega'\]"):
        sk.asym_sdpa(Q, K, V, num_frames=4, preset="mast3r", layer=0)
    with pytest.raises(ValueError, match=r"layer=14 is out of range for preset 'da3': allowed 0..13"):
        sk.asym_sdpa(Q, K, V, num_frames=4, preset="da3", layer=14)
    with pytest.raises(TypeError, match="preset must be a str or spark3r_kernels.Preset, got int"):
        sk.asym_sdpa(Q, K, V, num_frames=4, preset=3, layer=0)


def test_preset_and_layer_go_together():
    with pytest.raises(ValueError, match="preset and layer go together"):
        sk.asym_sdpa(Q, K, V, num_frames=4, preset="vggt")
    with pytest.raises(ValueError, match="preset and layer go together"):
        sk.asym_sdpa(Q, K, V, num_frames=4, layer=3)


def test_unknown_backend():
    with pytest.raises(ValueError, match=r"unknown backend='flash'; allowed: 'auto', 'torch', 'triton', 'cuda'"):
        sk.asym_sdpa(Q, K, V, num_frames=4, backend="flash")


def test_backend_not_available_for_device():
    with pytest.raises(ValueError, match=r"backend='cuda' needs CUDA tensors, got tensors on cpu"):
        sk.frame_stride_attention(Q, K, V, num_frames=4, r_kv=2, backend="cuda")


def test_triton_on_cpu_without_interpreter(monkeypatch):
    monkeypatch.setenv("TRITON_INTERPRET", "0")
    with pytest.raises(ValueError, match=r"backend='triton' needs CUDA tensors \(or CPU tensors with TRITON_INTERPRET"):
        sk.frame_stride_attention(Q, K, V, num_frames=4, r_kv=2, backend="triton")


def test_environment_override(monkeypatch):
    monkeypatch.setenv("SPARK3R_BACKEND", "nonsense")
    with pytest.raises(ValueError, match=r"unknown SPARK3R_BACKEND \(environment variable\)='nonsense'"):
        sk.asym_sdpa(Q, K, V, num_frames=4)
    monkeypatch.setenv("SPARK3R_BACKEND", "torch")
    sk.asym_sdpa(Q, K, V, num_frames=4)  # explicit and valid: works


def test_fused_backend_takes_grad(device):
    pytest.importorskip("triton")
    q, k, v = (t.to(device).requires_grad_() for t in qkv(D=32))
    out = sk.frame_stride_attention(q, k, v, num_frames=4, r_kv=2, backend="triton")  # the interpreter on CPU
    out.sum().backward()
    assert q.grad is not None and k.grad is not None and v.grad is not None
    if device.type == "cpu":
        with pytest.raises(ValueError, match="backend='cuda' needs CUDA tensors"):
            sk.frame_stride_attention(q, k, v, num_frames=4, r_kv=2, backend="cuda")


def test_float64_runs_the_reference_and_fused_backends_refuse_it(device):
    q, k, v = (t.double().to(device) for t in (Q, K, V))
    out = sk.asym_sdpa(q, k, v, num_frames=4, r_q=2, r_kv=2)  # "auto": the reference
    assert out.dtype == torch.float64
    want = sk.asym_sdpa(Q, K, V, num_frames=4, r_q=2, r_kv=2, backend="torch")
    torch.testing.assert_close(out.float().cpu(), want, atol=1e-5, rtol=1e-5)
    text = r"backend='triton' runs {} in float32, float16 or bfloat16, got torch.float64; use backend='torch'"
    with pytest.raises(TypeError, match=text.format("attention")):
        sk.frame_stride_attention(q, k, v, num_frames=4, r_kv=2, backend="triton")
    with pytest.raises(TypeError, match=text.format("plan")):
        sk.plan_merge(q, num_frames=4, r_q=2, backend="triton")
    with pytest.raises(TypeError, match=text.format("merge")):
        sk.merge(q, sk.plan_merge(q, num_frames=4, r_q=2), backend="triton")
    from spark3r_kernels import backends

    cuda = torch.device("cuda", 0)  # resolve reads only the device, dtype and limits: no GPU needed
    with pytest.raises(TypeError, match=r"backend='cuda' runs attention in float32, float16 or bfloat16"):
        backends.resolve("cuda", "attention", cuda, torch.float64, head_dim=64)
    with pytest.raises(TypeError, match=r"backend='cuda' runs plan in float16 or bfloat16 on tensor cores"):
        backends.resolve("cuda", "plan", cuda, torch.float32)
    # "cuda" runs attention with the Triton kernel, float32 included
    assert backends.resolve("cuda", "attention", cuda, torch.float32, head_dim=64) == "cuda"


@pytest.mark.parametrize("needs_grad", [False, True])
def test_cuda_backend_attention_has_the_triton_limits(needs_grad):
    from spark3r_kernels import backends

    cuda = torch.device("cuda", 0)
    kw = {"head_dim": 64, "needs_grad": needs_grad}
    assert backends.resolve("cuda", "attention", cuda, torch.float16, batch_heads=65_535, **kw) == "cuda"
    with pytest.raises(ValueError, match=r"backend='cuda' runs attention for B \* H <= 65535, got 70000"):
        backends.resolve("cuda", "attention", cuda, torch.float16, batch_heads=70_000, **kw)


@pytest.mark.parametrize(
    ("kwargs", "text"),
    [
        ({"attn_mask": torch.ones(1)}, "attn_mask"),
        ({"dropout_p": 0.1}, "dropout_p=0.1"),
        ({"is_causal": True}, "is_causal=True"),
        ({"enable_gqa": True}, "enable_gqa=True"),
    ],
)
def test_sdpa_extras_are_not_part_of_the_method(kwargs, text):
    with pytest.raises(ValueError, match=f"asym_sdpa does not support {text}: Spark3R reduces plain"):
        sk.asym_sdpa(Q, K, V, num_frames=4, **kwargs)


def test_metric_shape():
    with pytest.raises(ValueError, match=r"metric must be \(B, N, C\) = \(1, 56, C\), got \(1, 55, 3\)"):
        sk.asym_sdpa(Q, K, V, num_frames=4, r_q=2, metric=torch.randn(1, 55, 3))


def test_plan_mismatch():
    plan = sk.plan_merge(Q, num_frames=4, r_q=2)
    with pytest.raises(ValueError, match=r"x of shape \(1, 2, 28, 8\) does not fit the plan"):
        sk.merge(Q[:, :, :28], plan)
    with pytest.raises(ValueError, match=r"y of shape .* does not fit the plan: expected batch 1 and \d+ rows"):
        sk.unmerge(Q, plan)
    with pytest.raises(TypeError, match="plan must be a spark3r_kernels.MergePlan"):
        sk.merge(Q, "plan")


def test_bad_group_size_and_special():
    with pytest.raises(ValueError, match="group_size must be >= 1, got 0"):
        sk.plan_merge(Q, num_frames=4, r_q=2, group_size=0)
    with pytest.raises(ValueError, match="num_special must be >= 0, got -1"):
        sk.plan_merge(Q, num_frames=4, r_q=2, num_special=-1)
    with pytest.raises(TypeError, match="protect_first_frame must be a bool"):
        sk.plan_merge(Q, num_frames=4, r_q=2, protect_first_frame=1)


@pytest.mark.parametrize(
    ("capability", "loadable", "want"),
    [((9, 0), True, "cuda"), ((9, 0), False, "triton"), ((8, 0), True, "triton")],
)
def test_auto_table_per_arch_and_cuda_fallback(monkeypatch, capability, loadable, want):
    from spark3r_kernels import backends

    # The shipped table picks Triton everywhere (its packed matching beats the CUDA wgmma one on Hopper); a
    # "cuda" entry, as here, must fall back to Triton where the extension cannot load.
    assert all(b == "triton" for row in backends.AUTO_CUDA_BACKEND.values() for b in row.values())
    monkeypatch.setitem(backends.AUTO_CUDA_BACKEND, 9, {**backends.AUTO_CUDA_BACKEND[9], "plan": "cuda"})
    monkeypatch.delenv("SPARK3R_BACKEND", raising=False)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
    monkeypatch.setattr(backends, "_cuda_loadable", lambda: loadable)
    cuda = torch.device("cuda", 0)  # resolve reads only the device, dtype and limits: no GPU needed
    assert backends.resolve("auto", "plan", cuda, torch.float16) == want
    assert backends.resolve("auto", "attention", cuda, torch.float16, head_dim=64) == "triton"
    # what the first choice cannot run goes to the next backend that can
    assert backends.resolve("auto", "plan", cuda, torch.float32) == "triton"
    assert backends.resolve("auto", "attention", cuda, torch.float16, head_dim=80) == "torch"
    # grad changes nothing: every fused backend has its backward (the Triton kernels)
    assert backends.resolve("auto", "attention", cuda, torch.float16, head_dim=64, needs_grad=True) == "triton"
    assert backends.resolve("auto", "merge", cuda, torch.bfloat16, needs_grad=True) == "triton"
    assert backends.resolve("auto", "attention", cuda, torch.float16, head_dim=80, needs_grad=True) == "torch"
    # float64 goes to the reference
    assert backends.resolve("auto", "attention", cuda, torch.float64, head_dim=64, needs_grad=True) == "torch"
    assert backends.resolve("auto", "plan", cuda, torch.float64) == "torch"


# ----------------------------------------------------------------------------- every argument, every layer
@pytest.mark.parametrize(
    ("kwargs", "error", "text"),
    [
        ({"backend": "nope"}, ValueError, "unknown backend='nope'"),
        ({"r_q": 0}, ValueError, "r_q must be an integer >= 1, got 0"),
        ({"multiplier": 0}, ValueError, "multiplier must be an integer >= 1, got 0"),
        ({"scale": "0.5"}, TypeError, r"scale must be a real number or None, got str \('0.5'\)"),
        ({"group_size": 0}, ValueError, "group_size must be >= 1, got 0"),
        ({"patch_hw": (2, 4)}, ValueError, r"patch_hw=\(2, 4\) does not fit the frame"),
        ({"metric": torch.randn(1, 55, 3)}, ValueError, r"metric must be \(B, N, C\)"),
        ({"protect_first_frame": "yes"}, TypeError, "protect_first_frame must be a bool"),
    ],
)
def test_a_skipped_layer_still_validates_its_arguments(kwargs, error, text):
    with pytest.raises(error, match=text):
        sk.asym_sdpa(Q, K, V, num_frames=4, preset="vggt_omega", layer=2, **kwargs)
    # and the same call on a skipped layer with valid arguments runs plain SDPA
    torch.testing.assert_close(
        sk.asym_sdpa(Q, K, V, num_frames=4, preset="vggt_omega", layer=2), F.scaled_dot_product_attention(Q, K, V)
    )


def test_multiplier_and_scale_are_checked_without_preset_too():
    with pytest.raises(ValueError, match="multiplier must be an integer >= 1, got 0"):
        sk.asym_sdpa(Q, K, V, num_frames=4, multiplier=0)
    for bad in ("x", None.__class__, True, [1.0]):
        with pytest.raises(TypeError, match="scale must be a real number or None"):
            sk.asym_sdpa(Q, K, V, num_frames=4, scale=bad)
        with pytest.raises(TypeError, match="scale must be a real number or None"):
            sk.frame_stride_attention(Q, K, V, num_frames=4, r_kv=2, scale=bad)
    out = sk.asym_sdpa(Q, K, V, num_frames=4, r_q=1, r_kv=1, scale=torch.tensor(0.5).item())
    torch.testing.assert_close(out, F.scaled_dot_product_attention(Q, K, V, scale=0.5))


@pytest.mark.parametrize(
    "shape", [(1, 2, 56, 0), (0, 2, 56, 8), (1, 0, 56, 8), (1, 2, 0, 8)], ids=["D=0", "B=0", "H=0", "N=0"]
)
def test_empty_inputs_give_sdpas_result(shape, device):
    q, k, v = (torch.randn(shape, device=device) for _ in range(3))
    want = F.scaled_dot_product_attention(q, k, v)
    for backend in ("auto", "torch", "triton"):
        out = sk.asym_sdpa(q, k, v, num_frames=4, r_q=2, r_kv=2, backend=backend)
        assert out.shape == want.shape and out.dtype == want.dtype
        out = sk.frame_stride_attention(q, k, v, num_frames=4, r_kv=2, backend=backend)
        assert out.shape == want.shape
    plan = sk.plan_merge(q, num_frames=4, r_q=2) if shape[1] * shape[3] else None  # C = H*D = 0: an error
    if plan is not None:
        assert sk.unmerge(sk.merge(q, plan), plan).shape == q.shape


def test_no_keys_gives_zeros_like_sdpa():
    q, k = torch.randn(1, 2, 5, 8), torch.randn(1, 2, 0, 8)
    out = sk.frame_stride_attention(q, k, k, num_frames=3, r_kv=2)
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k, k))


def test_metric_without_channels_is_an_error():
    with pytest.raises(ValueError, match=r"metric of shape \(1, 56, 0\) has C = 0 channels"):
        sk.asym_sdpa(Q, K, V, num_frames=4, r_q=2, metric=torch.randn(1, 56, 0))
    with pytest.raises(ValueError, match="metric_or_q of shape .* has C = 0 channels"):
        sk.plan_merge(torch.randn(1, 56, 0), num_frames=4, r_q=2)


def test_fused_backends_refuse_what_their_kernels_do_not_run(device):
    with pytest.raises(ValueError, match=r"backend='triton' runs attention for head dims \(32, 64, 128\), got D=8"):
        sk.asym_sdpa(Q.to(device), K.to(device), V.to(device), num_frames=4, r_q=2, backend="triton")
    # auto on CPU is the reference, whatever the head dim
    sk.asym_sdpa(Q, K, V, num_frames=4, r_q=2, backend="auto")
