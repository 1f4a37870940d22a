"""``python -m spark3r_kernels info``: what would run here, and why, in one screen (or as JSON for a bug report).

Versions, the device, the backend ``"auto"`` picks per op, the kernel each fused op runs (Triton or the
warp-specialized Gluon one, and why not the other), the CUDA extension's state (built, buildable, or what is
missing) and the environment variables that change any of it. Nothing is compiled or built: it only asks.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import platform
import sys

import torch

ENVIRONMENT_VARIABLES = (
    "SPARK3R_BACKEND",
    "SPARK3R_ATTENTION_KERNEL",
    "SPARK3R_MATCHING_KERNEL",
    "SPARK3R_BACKWARD_KERNEL",
    "SPARK3R_TRITON_AUTOTUNE",
    "SPARK3R_CACHE_DIR",
    "SPARK3R_BUILD_CUDA",
    "TRITON_INTERPRET",
    "CUDA_VISIBLE_DEVICES",
)
# The fused ops' kernel families: (family, module under spark3r_kernels.triton, what its variable selects).
_FAMILIES = (
    ("attention", "attention", "frame-stride attention forward"),
    ("matching", "matching", "grouped cosine matching"),
    ("backward", "attention_backward", "frame-stride attention backward"),
)
_HEAD_DIMS = (64, 128)  # the models' head dims


def _triton_state() -> tuple[str | None, str | None]:
    """(Triton's version or None, why the fused kernels cannot run here or None)."""
    try:
        import triton
    except ImportError as exc:
        return None, f"Triton is not installed ({exc}): `pip install spark3r_kernels[triton]`"
    return triton.__version__, None


def _kernel_choice(family: str, module_name: str, device: torch.device, dtype: torch.dtype) -> dict:
    """What ``kernel="auto"`` of ``family`` runs for ``dtype`` on ``device`` (per head dim where that decides),
    under the same rule the op applies (:func:`spark3r_kernels.triton.attention.choose_warp_specialized`)."""
    from .triton import _gluon
    from .triton import attention as tfa

    module = importlib.import_module(f"spark3r_kernels.triton.{module_name}")
    variable = module.KERNEL_VARIABLE
    entry: dict = {"variable": variable, "value": os.environ.get(variable) or None}
    try:
        kernel = tfa.resolve_kernel("auto", variable)
    except ValueError as exc:
        entry.update(runs=None, why=str(exc))
        return entry
    why_not = tfa.hopper_gluon_unsupported(torch.empty(1, dtype=dtype, device=device))
    if why_not is None and _gluon.failed(family):
        why_not = f"it failed to compile in this process ({_gluon._FAILED[family]})"
    entry["gluon_unavailable_because"] = why_not
    default = module.WARP_SPECIALIZED_BY_DEFAULT
    ws = getattr(module, "_ws", None)
    head_dims = getattr(ws, "SUPPORTED_HEAD_DIMS", None)
    if head_dims is None:  # matching: no head-dim limit of its own
        entry["runs"] = (
            "warp_specialized"
            if tfa.choose_warp_specialized(kernel, why_not, bool(default), family=family)
            else "triton"
        )
        return entry
    runs = {}
    for head_dim in _HEAD_DIMS:
        reason = why_not or (None if head_dim in head_dims else f"it runs head dims {head_dims}")
        by_default = head_dim in default if isinstance(default, tuple) else bool(default)
        chosen = tfa.choose_warp_specialized(kernel, reason, by_default, family=family)
        runs[f"D={head_dim}"] = "warp_specialized" if chosen else "triton"
    entry["runs"] = runs
    return entry


def auto_backends(requested: str, device: torch.device, dtype: torch.dtype, head_dim: int = 64) -> dict[str, str]:
    """The backend each op resolves to for ``requested`` (after ``SPARK3R_BACKEND``), as the ops resolve it for
    a one-head batch of ``head_dim`` (the attention's choice depends on the head dim)."""
    from . import backends

    limits = {"attention": {"head_dim": head_dim, "batch_heads": 1}}
    return {op: backends.resolve(requested, op, device, dtype, **limits.get(op, {})) for op in backends.OPS}


def _cuda_extension_state() -> dict:
    from .cuda import _build

    state: dict = {"loaded": _build.is_loaded()}
    state["ahead_of_time_module"] = importlib.util.find_spec(_build.AOT_MODULE) is not None
    from torch.utils import cpp_extension

    state["nvcc"] = None if cpp_extension.CUDA_HOME is None else os.path.join(cpp_extension.CUDA_HOME, "bin", "nvcc")
    state["ninja"] = bool(cpp_extension.is_ninja_available())
    state["buildable_or_loadable"] = _build.loadable()
    if not state["buildable_or_loadable"]:
        state["how_to_build"] = _build.HOW_TO_BUILD
    return state


def _fp8_matching_state(device: torch.device, no_triton: str | None) -> str:
    """How the 8-bit matching metric (``quantize_metric``, ``accelerate(fp8_matching=True)``) would run here."""
    if device.type != "cuda":
        return "the reference (torch) on this device"
    if no_triton is not None:
        return "the reference (torch): no Triton"
    major, minor = torch.cuda.get_device_capability(device)
    if 10 * major + minor >= 89:
        return f"Triton on 8-bit tensor cores (sm_{major}{minor})"
    return f"Triton in float16 (sm_{major}{minor} has no 8-bit tensor-core MMA; e4m3 values are exact in float16)"


def report(device: torch.device | str | None = None, dtype: torch.dtype = torch.bfloat16) -> dict:
    """The environment report (what :func:`main` prints).

    Parameters
    ----------
    device : torch.device or str, optional
        The device to report on; default: the current CUDA device, else the CPU.
    dtype : torch.dtype
        The input dtype the backend and kernel choices are stated for (they depend on it).

    Returns
    -------
    dict
        JSON-serialisable: versions, ``device``, ``backend_auto`` (op -> backend), ``gluon``, ``kernels``
        (family -> what ``kernel="auto"`` runs, per head dim for attention and backward, and why Gluon does not
        run where it does not), ``fp8_matching`` (how the 8-bit matching would run), ``cuda_extension`` and the set
        ``environment`` variables.
    """
    from . import __version__, backends

    out: dict = {
        "spark3r_kernels": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
    }
    triton_version, no_triton = _triton_state()
    out["triton"] = triton_version
    if device is None:
        device = torch.device("cuda", torch.cuda.current_device()) if torch.cuda.is_available() else torch.device("cpu")
    device = torch.device(device)
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        out["device"] = {
            "name": props.name,
            "index": device.index,
            "capability": f"sm_{props.major}{props.minor}",
            "sms": props.multi_processor_count,
            "memory_gib": round(props.total_memory / 2**30, 1),
        }
    else:
        out["device"] = {"name": str(device), "note": "no CUDA device: backend='auto' runs the reference (torch)"}
    out["dtype"] = str(dtype).replace("torch.", "")
    try:
        requested = backends.requested("auto")
        out["backend_auto"] = auto_backends(requested, device, dtype)
    except (TypeError, ValueError) as exc:
        out["backend_auto"] = {"error": str(exc)}
    if no_triton is not None:
        out["kernels"] = {"error": no_triton}
    else:
        from .triton import _gluon

        out["gluon"] = {
            "available": _gluon.GLUON_AVAILABLE,
            "tested_triton_releases": list(_gluon.TESTED_TRITON_RELEASES),
            "this_release_tested": _gluon.tested_triton(),
        }
        out["kernels"] = {family: _kernel_choice(family, mod, device, dtype) for family, mod, _ in _FAMILIES}
    out["fp8_matching"] = _fp8_matching_state(device, no_triton)
    out["cuda_extension"] = _cuda_extension_state()
    out["environment"] = {name: os.environ[name] for name in ENVIRONMENT_VARIABLES if name in os.environ}
    return out


def _print_text(info: dict) -> None:
    dev = info["device"]
    print(
        f"spark3r_kernels {info['spark3r_kernels']} | Python {info['python']} | torch {info['torch']} "
        f"(CUDA {info['torch_cuda'] or 'none: CPU build'}) | Triton {info['triton'] or 'not installed'}"
    )
    if "capability" in dev:
        print(f"device: {dev['name']} ({dev['capability']}, {dev['sms']} SMs, {dev['memory_gib']} GiB)")
    else:
        print(f"device: {dev['name']} ({dev['note']})")
    auto = info["backend_auto"]
    if "error" in auto:
        print(f"backend='auto': {auto['error']}")
    else:
        print(
            f"backend='auto' for {info['dtype']} inputs (attention: D=64): "
            + ", ".join(f"{op} -> {b}" for op, b in auto.items())
        )
    kernels = info["kernels"]
    if "error" in kernels:
        print(f"fused kernels: {kernels['error']}")
    else:
        gluon = info["gluon"]
        tested = "a tested release" if gluon["this_release_tested"] else "not a tested release: no Gluon default"
        print(f"Gluon (warp-specialized kernels): {'available' if gluon['available'] else 'unavailable'}; {tested} "
              f"(tested: {', '.join(gluon['tested_triton_releases'])})")  # fmt: skip
        descriptions = {family: what for family, _, what in _FAMILIES}
        for family, entry in kernels.items():
            runs = entry.get("runs")
            if isinstance(runs, dict):
                runs = ", ".join(f"{d}: {k}" for d, k in runs.items())
            line = f"  {descriptions[family]}: {runs if runs else entry.get('why')}"
            line += f"  [{entry['variable']}={entry['value'] or '(unset)'}]"
            if entry.get("gluon_unavailable_because"):
                line += f"; Gluon not here: {entry['gluon_unavailable_because']}"
            print(line)
    print(f"8-bit matching (opt-in: quantize_metric, accelerate(fp8_matching=True)): {info['fp8_matching']}")
    ext = info["cuda_extension"]
    if ext["loaded"]:
        state = "loaded"
    elif ext["ahead_of_time_module"]:
        state = "built ahead of time (spark3r_kernels._cuda_ops)"
    elif ext["buildable_or_loadable"]:
        state = "not built yet; buildable here (`python -m spark3r_kernels build`, or on first use of backend='cuda')"
    elif info["torch_cuda"] is None:
        state = "not buildable with a CPU build of torch; backend='auto' does not need it"
    else:
        missing = [name for name, ok in (("nvcc", ext["nvcc"]), ("ninja", ext["ninja"])) if not ok]
        state = f"not buildable here (missing: {', '.join(missing)}); backend='auto' does not need it"
    print(f"CUDA extension (backend='cuda'): {state}")
    env = info["environment"]
    print("environment: " + (", ".join(f"{k}={v}" for k, v in env.items()) if env else "no SPARK3R_*/Triton variables"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m spark3r_kernels info",
        description="What would run here and why: versions, device, backend='auto' per op, the kernel of each "
        "fused op (Triton or warp-specialized Gluon), the CUDA extension's state, the relevant environment "
        "variables. Builds and compiles nothing.",
    )
    parser.add_argument("--device", default=None, help="device to report on, e.g. cuda:1 (default: current or cpu)")
    parser.add_argument(
        "--dtype", default="bfloat16", choices=("float32", "float16", "bfloat16"), help="input dtype to report for"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON (for a bug report)")
    args = parser.parse_args(argv)
    if args.device is not None:
        try:
            device = torch.device(args.device)
        except RuntimeError as exc:
            parser.error(f"--device: {exc}")
        if device.type == "cuda" and not torch.cuda.is_available():
            parser.error(f"--device {args.device}: torch.cuda.is_available() is False here")
    else:
        device = None
    info = report(device, getattr(torch, args.dtype))
    if args.json:
        json.dump(info, sys.stdout, indent=1)
        print()
    else:
        _print_text(info)
    return 0
