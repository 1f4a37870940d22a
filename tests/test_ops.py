"""The registered operators (torch.library, namespace ``spark3r``): opcheck, autograd, torch.compile."""

import pytest
import torch
import torch.nn.functional as F

import spark3r_kernels as sk
from spark3r_kernels import backends, ops
from spark3r_kernels import reference as ref
from spark3r_kernels.synthetic import video_like_qkv

OPS = (
    "plan",
    "merge",
    "unmerge",
    "frame_stride_attention",
    "frame_stride_attention_lse",
    "frame_stride_attention_backward",
    "merge_backward",
    "unmerge_backward",
)
S, HW, SPECIAL = 6, (4, 5), 1
P = SPECIAL + HW[0] * HW[1]
PLAN_ARGS = (S, P, *HW, SPECIAL, 2, 4, True, 0)  # the LayoutKey: S, P, grid h, w, specials, r_q, G, protect, offset


def qkv(B=2, H=2, D=8, dtype=torch.float32, seed=0):
    # On a GPU machine the same tests run the Triton backend on CUDA tensors (the interpreter only runs on CPU).
    device = "cuda" if torch.cuda.is_available() else "cpu"
    return video_like_qkv(B, H, S, P, D, dtype=dtype, seed=seed, device=device)


def test_operators_are_registered_under_spark3r():
    for name in OPS:
        assert hasattr(torch.ops.spark3r, name), name
    q, _, _ = qkv()
    t2r, counts = torch.ops.spark3r.plan(q, *PLAN_ARGS, "torch")
    plan = sk.plan_merge(q, num_frames=S, r_q=2, patch_hw=HW, num_special=SPECIAL, group_size=4)
    assert torch.equal(t2r, plan.token_to_row) and counts.shape == (2, plan.num_rows)


@pytest.mark.parametrize("backend", ["torch", "triton"])
def test_opcheck_every_op(backend):
    """Schema, fake (meta) kernel against the real one, autograd registration, AOT dispatch with dynamic shapes."""
    if backend == "triton":
        pytest.importorskip("triton")
    # The interpreter runs one program at a time: one head for "triton" (opcheck runs each case many times).
    q, k, v = qkv(H=1, D=32) if backend == "triton" else qkv()
    t2r, counts = ops.plan(q, *PLAN_ARGS, "torch")
    qg, kg, vg = (t.clone().requires_grad_() for t in (q, k, v))
    merged = ops.merge(q, t2r, counts, "torch")
    out, lse = ops.frame_stride_attention_lse(merged, k, v, S, 2, 0.3, "torch")
    grad = torch.randn_like(out)
    cases = [
        (ops.merge, (qg, t2r, counts, backend)),
        (ops.unmerge, (merged[:, 0].clone().requires_grad_(), t2r, backend)),  # (B, R, C) layout
        # its backward without a saved LSE: the fused one recomputes it
        (ops.frame_stride_attention, (merged.clone().requires_grad_(), kg, vg, S, 2, 0.3, backend)),
        (ops.frame_stride_attention_lse, (merged.clone().requires_grad_(), kg, vg, S, 2, 0.3, backend)),
        (ops.frame_stride_attention_backward, (grad, merged, k, v, out, lse, S, 2, 0.3, backend)),
    ]
    if backend == "torch":  # the Triton matching is checked by its own tests; the rest is backend-independent
        cases += [
            (ops.merge, (qg[:, 0], t2r, counts, backend)),  # (B, N, C) layout
            (ops.unmerge, (merged.clone().requires_grad_(), t2r, backend)),
            (ops.frame_stride_attention, (qg, kg, vg, S, 1, 0.3, backend)),
            (ops.frame_stride_attention_backward, (grad, merged, k, v, out, None, S, 2, 0.3, backend)),
            (ops.merge_backward, (merged, t2r, counts, backend)),
            (ops.unmerge_backward, (q, t2r, counts.shape[1], backend)),
            (ops.plan, (q, *PLAN_ARGS, backend)),
            (ops.plan, (q[:, 0].contiguous(), S, P, *HW, SPECIAL, 3, 6, False, 2, backend)),
        ]
    # Under the interpreter, the static AOT check repeats the dynamic one's kernel runs: skipped for "triton".
    utils = ("test_schema", "test_autograd_registration", "test_faketensor", "test_aot_dispatch_dynamic")
    kw = {"test_utils": utils} if backend == "triton" else {}
    for op, args in cases:
        torch.library.opcheck(op, args, **kw)


def test_training_forward_returns_the_row_logsumexp():
    pytest.importorskip("triton")
    q, k, v = qkv(D=32, seed=9)
    q = q[:, :, 3:40]
    k_kept = ref.kept_frames(k, S, 2)
    want = torch.logsumexp(0.3 * q @ k_kept.transpose(-1, -2), dim=-1)
    for backend in ("torch", "triton"):
        out, lse = ops.frame_stride_attention_lse(q, k, v, S, 2, 0.3, backend)
        assert lse.dtype == torch.float32 and lse.shape == q.shape[:3]
        torch.testing.assert_close(lse, want, atol=2e-5, rtol=1e-5)
        torch.testing.assert_close(out, ops.frame_stride_attention(q, k, v, S, 2, 0.3, backend))


def test_gradcheck_through_the_operators():
    q, k, v = (t.double().requires_grad_() for t in video_like_qkv(1, 1, 3, 5, 3, seed=2))
    t2r, counts = ops.plan(q.detach().float(), 3, 5, 2, 2, 1, 2, 20, False, 0, "torch")
    assert counts.shape[1] < 15  # something merges

    def fn(q, k, v):
        y = ops.frame_stride_attention(ops.merge(q, t2r, counts, "torch"), k, v, 3, 2, 0.7, "torch")
        return ops.unmerge(y, t2r, "torch")

    assert torch.autograd.gradcheck(fn, (q, k, v))


def test_operator_gradients_equal_reference_autograd():
    q, k, v = (t.requires_grad_() for t in qkv(seed=3))
    out = sk.asym_sdpa(q, k, v, num_frames=S, patch_hw=HW, num_special=SPECIAL, r_q=2, r_kv=2, group_size=4)
    grad = torch.randn_like(out)
    got = torch.autograd.grad(out, (q, k, v), grad)
    plan = sk.plan_merge(q.detach(), num_frames=S, r_q=2, patch_hw=HW, num_special=SPECIAL, group_size=4)
    y = ref.frame_stride_attention(ref.merge(q, plan), k, v, num_frames=S, r_kv=2, scale=8**-0.5)
    want = torch.autograd.grad(ref.unmerge(y, plan), (q, k, v), grad)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_a_registered_backward_lets_its_backend_take_grad(monkeypatch):
    """The plug for fused backward kernels: once registered, the API routes grad to that backend's formula."""
    pytest.importorskip("triton")
    calls = []

    def backward(grad, q, k, v, out, lse, *, num_frames, r_kv, scale):
        calls.append((r_kv, lse.shape))
        return ref.frame_stride_attention_backward(grad, q, k, v, out, num_frames=num_frames, r_kv=r_kv, scale=scale)

    monkeypatch.setitem(backends.BACKWARD, ("attention", "triton"), backward)
    q, k, v = (t.requires_grad_() for t in qkv(D=32))
    out = sk.frame_stride_attention(q, k, v, num_frames=S, r_kv=3, backend="triton")
    out.sum().backward()
    # The forward ran the training variant: the backward got its (B, H, Lq) LSE.
    assert calls == [(3, q.shape[:3])] and q.grad is not None and k.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="unknown op"):
        ops.register_backward("plan", "triton", backward)


def test_backend_functions_are_looked_up_once():
    q, k, v = qkv()
    sk.asym_sdpa(q, k, v, num_frames=S, patch_hw=HW, num_special=SPECIAL, r_q=2, r_kv=2, backend="torch")
    fn = backends.function("torch", "merge")
    assert fn is ref.merge and backends._FUNCTIONS[("torch", "merge")] is fn


def _asym(q, k, v, backend="auto"):
    kw = {"patch_hw": HW, "num_special": SPECIAL, "group_size": 4, "backend": backend}
    return sk.asym_sdpa(q, k, v, num_frames=S, r_q=2, r_kv=2, **kw)


@pytest.mark.parametrize("dynamic", [False, True])
def test_asym_sdpa_compiles_without_graph_break(dynamic):
    torch._dynamo.reset()
    q, k, v = qkv(seed=4)
    compiled = torch.compile(_asym, fullgraph=True, dynamic=dynamic)
    torch.testing.assert_close(compiled(q, k, v), _asym(q, k, v))
    q[1, 0, 3 * P + 7, 0] = float("nan")  # one more row: the data-dependent row count R at work
    want = _asym(q, k, v)
    got = compiled(q, k, v)
    assert torch.equal(got.isnan(), want.isnan())
    torch.testing.assert_close(got.nan_to_num(), want.nan_to_num())


@pytest.mark.parametrize("backend", ["torch", "triton"])
def test_compiled_training_step_matches_eager(backend):
    """fullgraph=True over forward and backward; with "triton" the fused kernels (the training forward that saves
    the LSE, the fused backward) run inside the compiled graph."""
    if backend == "triton":
        pytest.importorskip("triton")
    torch._dynamo.reset()
    q, k, v = (t.requires_grad_() for t in qkv(D=32 if backend == "triton" else 8, seed=5))
    compiled = torch.compile(_asym, fullgraph=True, backend="aot_eager")
    grads = torch.autograd.grad(compiled(q, k, v, backend).square().sum(), (q, k, v))
    want = torch.autograd.grad(_asym(q, k, v, backend).square().sum(), (q, k, v))
    for a, b in zip(grads, want, strict=True):
        torch.testing.assert_close(a, b)
    torch._dynamo.reset()


def test_the_public_pipeline_compiles_without_graph_break():
    torch._dynamo.reset()

    def pipeline(q, k, v):
        plan = sk.plan_merge(q, num_frames=S, r_q=3, patch_hw=HW, num_special=SPECIAL)
        y = sk.frame_stride_attention(sk.merge(q, plan), k, v, num_frames=S, r_kv=3)
        return sk.unmerge(y, plan)

    q, k, v = qkv(seed=6)
    torch.testing.assert_close(torch.compile(pipeline, fullgraph=True, backend="aot_eager")(q, k, v), pipeline(q, k, v))


def test_meta_tensors_give_shapes_like_sdpa():
    q, k, v = (t.to("meta") for t in qkv())
    out = _asym(q, k, v)
    assert out.device.type == "meta" and out.shape == q.shape and out.dtype == q.dtype
    assert F.scaled_dot_product_attention(q, k, v).shape == out.shape
    plan = sk.plan_merge(q, num_frames=S, r_q=2, patch_hw=HW, num_special=SPECIAL)
    assert plan.token_to_row.device.type == "meta" and plan.num_rows == plan.layout.num_rows
    assert sk.frame_stride_attention(q[:, :, :5], k, v, num_frames=S, r_kv=2).shape == (2, 2, 5, 8)


# ----------------------------------------------------------------------------- GPU (skipped on CPU)
gpu = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@gpu
@pytest.mark.parametrize("backend", ["torch", "triton", "cuda"])
def test_opcheck_every_op_on_the_gpu(backend):
    S_, P_ = 5, 1 + 36
    q, k, v = video_like_qkv(2, 2, S_, P_, 64, dtype=torch.float16, seed=7, device="cuda")
    key = (S_, P_, 6, 6, 1, 2, 20, True, 0)
    t2r, counts = ops.plan(q, *key, "torch")
    merged = ops.merge(q, t2r, counts, "torch")
    out, lse = ops.frame_stride_attention_lse(merged, k, v, S_, 2, 0.125, "torch")
    for op, args in [
        (ops.plan, (q, *key, backend)),
        (ops.merge, (q, t2r, counts, backend)),
        (ops.unmerge, (merged, t2r, backend)),
        (ops.frame_stride_attention, (merged, k, v, S_, 2, 0.125, backend)),
        (ops.frame_stride_attention_lse, (merged, k, v, S_, 2, 0.125, backend)),
        (ops.frame_stride_attention_backward, (torch.randn_like(out), merged, k, v, out, lse, S_, 2, 0.125, backend)),
        (ops.frame_stride_attention_backward, (torch.randn_like(out), merged, k, v, out, None, S_, 2, 0.125, backend)),
    ]:
        torch.library.opcheck(op, args, test_utils=("test_schema", "test_faketensor", "test_aot_dispatch_dynamic"))


@gpu
def test_asym_sdpa_compiles_on_the_gpu():
    torch._dynamo.reset()
    q, k, v = video_like_qkv(1, 4, 8, 1 + 36, 64, dtype=torch.bfloat16, seed=8, device="cuda")

    def f(q, k, v):
        return sk.asym_sdpa(q, k, v, num_frames=8, num_special=1, r_q=2, r_kv=3)

    torch.testing.assert_close(torch.compile(f, fullgraph=True)(q, k, v), f(q, k, v))
