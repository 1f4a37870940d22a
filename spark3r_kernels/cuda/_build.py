"""Finding or building the csrc/ extension: the ahead-of-time module first, else a JIT build cached on disk.

Nothing here runs at import time. :func:`load` (called by the first op of the cuda backend) and :func:`build`
(which ``python -m spark3r_kernels build`` calls) use the ahead-of-time module ``spark3r_kernels._cuda_ops``
when ``SPARK3R_BUILD_CUDA=1 pip install --no-build-isolation .`` built it; otherwise they compile csrc/ with
``torch.utils.cpp_extension.load`` (nvcc + ninja, about half a minute on 16 cores) into
``<cache>/<source hash>-sm<arch>``, once per source version, torch / CUDA version and GPU arch. ``<cache>`` is
``$SPARK3R_CACHE_DIR``, else ``$XDG_CACHE_HOME/spark3r_kernels``, else ``~/.cache/spark3r_kernels``.

A compile never starts silently: one line says what is compiled, for which arch, why and where it is cached,
and one line when it is done. They go to the logger ``spark3r_kernels.cuda`` when logging is configured to show
its INFO records, else to stderr.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import logging
import os
import sys
import threading
import time
from pathlib import Path

import torch

__all__ = ["BuildError", "build", "cache_dir", "csrc_dir", "is_loaded", "load", "loadable", "source_hash"]

AOT_MODULE = "spark3r_kernels._cuda_ops"
LIBRARY = "spark3r_cuda"

HOW_TO_BUILD = (
    "The extension compiles on first use on a machine with an NVIDIA GPU (compute capability 8.0 or newer) and "
    "a CUDA build of PyTorch; that needs the CUDA toolkit's nvcc (matching torch.version.cuda) and ninja "
    "(`pip install ninja`). Or build it ahead of time: `python -m spark3r_kernels build`, or "
    "`SPARK3R_BUILD_CUDA=1 pip install --no-build-isolation .` in the repository. Without them, the Triton "
    "kernels need no compiler: `SPARK3R_BACKEND=triton` (or backend='triton'; backend='torch' on CPU)."
)

_log = logging.getLogger("spark3r_kernels.cuda")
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
    raise BuildError(f"cannot find the csrc/ sources next to {here.parents[1]}. {HOW_TO_BUILD}")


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
    """Where the JIT build of source hash ``digest`` for ``sm_<arch>`` lives."""
    base = os.environ.get("SPARK3R_CACHE_DIR")
    if not base:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (
            os.path.join(xdg, "spark3r_kernels")
            if xdg
            else os.path.join(os.path.expanduser("~"), ".cache", "spark3r_kernels")
        )
    return Path(base) / f"{digest}-sm{arch}"


def arch_for(capability: tuple[int, int]) -> str:
    """The nvcc target of a compute capability: ``"90a"`` on 9.0 (the wgmma GEMM needs the arch-specific
    target, which runs on 9.0 only), else ``"<major><minor>"``."""
    major, minor = capability
    return f"{major}{minor}" + ("a" if (major, minor) == (9, 0) else "")


def library_path(arch: str, digest: str) -> Path:
    """The shared library a JIT build of ``digest`` for ``sm_<arch>`` produces."""
    from torch.utils import cpp_extension

    return cache_dir(arch, digest) / f"{LIBRARY}_{digest}{getattr(cpp_extension, 'LIB_EXT', '.so')}"


def build_message(arch: str, digest: str, num_files: int) -> str:
    """The line announcing a JIT compile (what, for which arch, why, where)."""
    return (
        f"spark3r_kernels: compiling the CUDA extension ({num_files} csrc/ files, nvcc) for sm_{arch}: first use of "
        f"source version {digest} on this arch, no cached build in {cache_dir(arch, digest)}. This takes about a "
        "minute once; `python -m spark3r_kernels build` does it ahead of time."
    )


def _announce(message: str) -> None:
    # Logging when the application shows our INFO records; otherwise stderr, so a long compile is never silent.
    if _log.isEnabledFor(logging.INFO) and _log.hasHandlers():
        _log.info(message)
    else:
        print(message, file=sys.stderr, flush=True)


def _no_gpu_message() -> str:
    return (
        f"spark3r_kernels' cuda backend needs a CUDA GPU, but torch.cuda.is_available() is False here "
        f"(torch {torch.__version__}, CUDA build: {torch.version.cuda or 'none, a CPU-only wheel'}). {HOW_TO_BUILD}"
    )


def _load_aot() -> str | None:
    spec = importlib.util.find_spec(AOT_MODULE)
    if spec is None or spec.origin is None:
        return None
    torch.ops.load_library(spec.origin)
    return spec.origin


def loadable() -> bool:
    """Whether :func:`load` can succeed without a GPU query: already loaded, an ahead-of-time module, or the
    toolchain for a JIT build (nvcc via CUDA_HOME, and ninja). ``backend="auto"`` uses it to stay on the Triton
    kernels on a machine without a toolchain instead of failing."""
    if _loaded_from is not None or importlib.util.find_spec(AOT_MODULE) is not None:
        return True
    return _toolchain_present()


@functools.lru_cache(maxsize=1)
def _toolchain_present() -> bool:
    # Probed once per process: is_ninja_available() starts a subprocess.
    from torch.utils import cpp_extension

    return cpp_extension.CUDA_HOME is not None and cpp_extension.is_ninja_available()


def _check_toolchain() -> None:
    from torch.utils import cpp_extension

    if cpp_extension.CUDA_HOME is None:
        raise BuildError(
            "building the cuda backend needs the CUDA toolkit (nvcc), which was not found: set CUDA_HOME or put "
            f"nvcc on PATH (toolkit version matching torch.version.cuda = {torch.version.cuda}). {HOW_TO_BUILD}"
        )
    if not cpp_extension.is_ninja_available():
        raise BuildError(f"building the cuda backend needs ninja: `pip install ninja`. {HOW_TO_BUILD}")


def _jit_build(arch: str, *, verbose: bool = False) -> str:
    """Compile (or reuse the cached build of) csrc/ for ``sm_<arch>`` and register its ops; returns the library."""
    from torch.utils import cpp_extension

    _check_toolchain()
    root = csrc_dir()
    digest = source_hash(root)
    build_dir = cache_dir(arch, digest)
    build_dir.mkdir(parents=True, exist_ok=True)
    compiled, _ = _sources(root)
    cached = library_path(arch, digest).is_file()
    if not cached:
        _announce(build_message(arch, digest, len(compiled)))
    start = time.perf_counter()
    flags = ["-O3", "-std=c++17"]
    try:
        path = cpp_extension.load(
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
            build_directory=str(build_dir),
            is_python_module=False,
            verbose=verbose,
        )
    except Exception as exc:  # the compiler's log is in the chained exception
        raise BuildError(
            f"building the cuda backend for sm_{arch} in {build_dir} failed: {exc}. "
            f"`spark3r_kernels.cuda.build(verbose=True)` shows the compiler's commands. {HOW_TO_BUILD}"
        ) from exc
    if not cached:
        _announce(f"spark3r_kernels: CUDA extension built in {time.perf_counter() - start:.1f} s: {path}")
    return str(path)


def load(device: torch.device | None = None, *, verbose: bool = False) -> str:
    """Register ``torch.ops.spark3r_cuda`` (once per process): the ahead-of-time module if installed, else JIT.

    Parameters
    ----------
    device : torch.device, optional
        The CUDA device whose arch a JIT build targets (default: the current one).
    verbose : bool
        Print the compiler's commands and output during a JIT build.

    Returns
    -------
    str
        Path of the loaded shared library.

    Raises
    ------
    BuildError
        With what to install or run, when there is no GPU, no toolchain, or the build fails.
    """
    global _loaded_from
    if _loaded_from is not None:
        return _loaded_from
    with _lock:
        if _loaded_from is not None:
            return _loaded_from
        if not torch.cuda.is_available():
            raise BuildError(_no_gpu_message())
        if device is None or device.type != "cuda":
            device = torch.device("cuda", torch.cuda.current_device())
        origin = _load_aot()
        if origin is None:
            capability = torch.cuda.get_device_capability(device)
            if capability < (8, 0):
                raise BuildError(
                    f"the cuda backend needs compute capability 8.0 or newer (mma.sync bf16, cp.async); {device} is "
                    f"{capability[0]}.{capability[1]}. Use backend='triton' or 'torch'"
                )
            origin = _jit_build(arch_for(capability), verbose=verbose)
        _loaded_from = origin
        return origin


def build(device: torch.device | str | None = None, *, verbose: bool = False) -> str:
    """Build the CUDA extension now instead of on the first op call: :func:`load` (``device`` may be a string).

    Uses the ahead-of-time module when installed, else compiles csrc/ into the cache (a no-op when this source
    version is already built there) and registers the ops in this process. Returns the library's path; raises
    :class:`BuildError` when there is no GPU, no nvcc / ninja, or the compile fails (the message says how to
    build).
    """
    return load(None if device is None else torch.device(device), verbose=verbose)
