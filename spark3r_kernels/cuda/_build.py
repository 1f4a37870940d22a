"""Finding or building the csrc/ extension: ahead-of-time module first, else a JIT build cached on disk.

Nothing here runs at import time: :func:`load` is called by the first op of the cuda backend. The JIT build
(``torch.utils.cpp_extension.load`` with ninja) goes to ``$SPARK3R_CACHE_DIR`` or
``~/.cache/spark3r_kernels/<source hash>-sm<arch>``, so each source version is compiled once per GPU arch.
Environment: ``SPARK3R_CUDA_JIT=0`` forbids the JIT (only the ahead-of-time module is used),
``SPARK3R_VERBOSE_BUILD=1`` prints the compiler's output.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import threading
from pathlib import Path

import torch

__all__ = ["BuildError", "cache_dir", "csrc_dir", "is_loaded", "load", "source_hash"]

AOT_MODULE = "spark3r_kernels._cuda_ops"
LIBRARY = "spark3r_cuda"

_HOW_TO_BUILD = (
    "The extension compiles on first use on a machine with an NVIDIA GPU (sm_80 or newer) and a CUDA build of "
    "PyTorch; that needs the CUDA toolkit's nvcc (matching torch.version.cuda) and ninja (`pip install ninja`). "
    "Or build it ahead of time: `SPARK3R_BUILD_CUDA=1 pip install --no-build-isolation .` in the repository. "
    "Without a GPU use backend='torch' (or 'triton' with TRITON_INTERPRET=1)."
)

_lock = threading.Lock()
_loaded_from: str | None = None


class BuildError(RuntimeError):
    """The cuda backend cannot run here (no GPU, no toolchain, or the build failed); the message says why."""


def is_loaded() -> bool:
    """Whether the extension's ops are registered in this process (never triggers a build)."""
    return _loaded_from is not None


def csrc_dir() -> Path:
    """The csrc/ sources: the repository's (checkout or editable install), else the copy inside the package."""
    here = Path(__file__).resolve()
    for candidate in (here.parents[2] / "csrc", here.parents[1] / "csrc"):
        if (candidate / "bindings.cpp").is_file():
            return candidate
    raise BuildError(f"cannot find the csrc/ sources next to {here.parents[1]}. {_HOW_TO_BUILD}")


def _sources(root: Path) -> tuple[list[Path], list[Path]]:
    compiled = sorted(p for p in root.iterdir() if p.suffix in (".cu", ".cpp"))
    headers = sorted(p for p in root.iterdir() if p.suffix in (".cuh", ".h"))
    return compiled, headers


def source_hash(root: Path | None = None) -> str:
    """16 hex digits over every csrc/ file and the torch / CUDA versions it is compiled against."""
    root = csrc_dir() if root is None else root
    compiled, headers = _sources(root)
    digest = hashlib.sha256(f"{torch.__version__}|{torch.version.cuda}".encode())
    for path in compiled + headers:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def cache_dir(arch: str, digest: str) -> Path:
    base = os.environ.get("SPARK3R_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "spark3r_kernels")
    return Path(base) / f"{digest}-sm{arch}"


def _no_gpu_message() -> str:
    return (
        f"spark3r_kernels' cuda backend needs a CUDA GPU, but torch.cuda.is_available() is False here "
        f"(torch {torch.__version__}, CUDA build: {torch.version.cuda or 'none, a CPU-only wheel'}). {_HOW_TO_BUILD}"
    )


def _load_aot() -> str | None:
    spec = importlib.util.find_spec(AOT_MODULE)
    if spec is None or spec.origin is None:
        return None
    torch.ops.load_library(spec.origin)
    return spec.origin


def loadable() -> bool:
    """Whether :func:`load` can succeed without a GPU query: already loaded, an ahead-of-time module, or the
    toolchain for a JIT build (nvcc via CUDA_HOME, and ninja). Used by ``backend="auto"`` to keep a machine
    without a toolchain on the Triton kernels instead of failing."""
    if _loaded_from is not None or importlib.util.find_spec(AOT_MODULE) is not None:
        return True
    if os.environ.get("SPARK3R_CUDA_JIT", "1") == "0":
        return False
    return _toolchain_present()


@functools.lru_cache(maxsize=1)
def _toolchain_present() -> bool:
    # Probed once per process: is_ninja_available() starts a subprocess.
    from torch.utils import cpp_extension

    return cpp_extension.CUDA_HOME is not None and cpp_extension.is_ninja_available()


def _load_jit(device: torch.device) -> str:
    if os.environ.get("SPARK3R_CUDA_JIT", "1") == "0":
        raise BuildError(
            f"SPARK3R_CUDA_JIT=0 forbids compiling and no ahead-of-time module {AOT_MODULE} exists. " + _HOW_TO_BUILD
        )
    from torch.utils import cpp_extension

    if cpp_extension.CUDA_HOME is None:
        raise BuildError(
            "building the cuda backend needs the CUDA toolkit (nvcc), which was not found: set CUDA_HOME or put "
            f"nvcc on PATH (toolkit version matching torch.version.cuda = {torch.version.cuda}). {_HOW_TO_BUILD}"
        )
    if not cpp_extension.is_ninja_available():
        raise BuildError(f"building the cuda backend needs ninja: `pip install ninja`. {_HOW_TO_BUILD}")
    major, minor = torch.cuda.get_device_capability(device)
    if major < 8:
        raise BuildError(
            f"the cuda backend needs compute capability 8.0 or newer (mma.sync bf16, cp.async); {device} is "
            f"{major}.{minor}. Use backend='triton' or 'torch'"
        )
    # sm_90a (not sm_90): the wgmma attention variants need the arch-specific target, which runs on 9.0 only.
    arch = f"{major}{minor}" + ("a" if (major, minor) == (9, 0) else "")
    root = csrc_dir()
    digest = source_hash(root)
    build = cache_dir(arch, digest)
    build.mkdir(parents=True, exist_ok=True)
    compiled, _ = _sources(root)
    flags = ["-O3", "-std=c++17"]
    try:
        cpp_extension.load(
            name=f"{LIBRARY}_{digest}",
            sources=[str(p) for p in compiled],
            extra_cflags=flags,
            extra_cuda_cflags=[
                *flags,
                f"-gencode=arch=compute_{arch},code=sm_{arch}",
                "-lineinfo",
                *(["-DSPARK3R_SM90A=1"] if arch == "90a" else []),
            ],
            extra_include_paths=[str(root)],
            build_directory=str(build),
            is_python_module=False,
            verbose=os.environ.get("SPARK3R_VERBOSE_BUILD", "0") == "1",
        )
    except Exception as exc:  # the compiler's log is in the chained exception
        raise BuildError(f"building the cuda backend in {build} failed: {exc}. {_HOW_TO_BUILD}") from exc
    return str(build)


def load(device: torch.device | None = None) -> None:
    """Register ``torch.ops.spark3r_cuda`` (once per process): the ahead-of-time module if installed, else JIT.

    Raises
    ------
    BuildError
        With what to install or run, when there is no GPU, no toolchain, or the build fails.
    """
    global _loaded_from
    if _loaded_from is not None:
        return
    with _lock:
        if _loaded_from is not None:
            return
        if not torch.cuda.is_available():
            raise BuildError(_no_gpu_message())
        device = torch.device("cuda", torch.cuda.current_device()) if device is None else device
        origin = _load_aot() if os.environ.get("SPARK3R_CUDA_AOT", "1") != "0" else None
        _loaded_from = origin if origin is not None else _load_jit(device)
