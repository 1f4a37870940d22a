"""Optional ahead-of-time build of the csrc/ CUDA extension (``spark3r_kernels._cuda_ops``).

Metadata lives in pyproject.toml; this file only decides whether to compile the extension:

- ``SPARK3R_BUILD_CUDA=1``: build it (fails loudly when torch or the CUDA toolkit is missing);
- ``SPARK3R_BUILD_CUDA=0``: never build it;
- unset: build it only when torch can be imported at build time, sees a GPU and finds the CUDA toolkit.

On a CPU-only machine (or under pip's default build isolation, where torch is not importable) nothing is
compiled and ``pip install .`` installs the pure-Python package; the cuda backend then compiles itself on
first use on a GPU machine (see spark3r_kernels/cuda/_build.py; ``python -m spark3r_kernels build`` does
that ahead of time). To build into the install: ``SPARK3R_BUILD_CUDA=1 pip install --no-build-isolation .``.
``TORCH_CUDA_ARCH_LIST`` picks the archs (default here: 8.0 and 9.0a; 9.0a carries the Hopper wgmma matching
GEMM, which H100 / H200 run; a build without it runs the mma.sync GEMM there).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
CSRC = ROOT / "csrc"


class BuildPyWithSources(build_py):
    """Also ship csrc/ inside the package, so an installed (non-editable) copy can still JIT-build it."""

    def run(self) -> None:
        super().run()
        target = Path(self.build_lib) / "spark3r_kernels" / "csrc"
        target.mkdir(parents=True, exist_ok=True)
        for src in CSRC.iterdir():
            if src.suffix in (".cu", ".cuh", ".cpp", ".h"):
                shutil.copy2(src, target / src.name)


def _cuda_extension() -> tuple[list, dict]:
    flag = os.environ.get("SPARK3R_BUILD_CUDA", "").strip()
    if flag == "0":
        return [], {}
    forced = flag == "1"
    try:
        import torch
        from torch.utils.cpp_extension import CUDA_HOME, BuildExtension, CUDAExtension
    except ImportError as exc:
        if forced:
            raise RuntimeError(
                "SPARK3R_BUILD_CUDA=1 needs torch at build time: install torch first and run "
                "`SPARK3R_BUILD_CUDA=1 pip install --no-build-isolation .`"
            ) from exc
        return [], {}
    if not forced and not (torch.cuda.is_available() and CUDA_HOME is not None):
        return [], {}
    if CUDA_HOME is None:
        raise RuntimeError("SPARK3R_BUILD_CUDA=1 but the CUDA toolkit (nvcc) was not found: set CUDA_HOME")
    # 9.0a (not 9.0): the wgmma GEMM needs the arch-specific target (which runs on 9.0 only).
    archs = os.environ.setdefault("TORCH_CUDA_ARCH_LIST", "8.0;9.0a")
    sm90a = ["-DSPARK3R_SM90A=1"] if "9.0a" in archs.replace(" ", ";").split(";") else []
    sources = sorted(str(p.relative_to(ROOT)) for p in CSRC.iterdir() if p.suffix in (".cu", ".cpp"))
    ext = CUDAExtension(
        name="spark3r_kernels._cuda_ops",
        sources=sources,
        include_dirs=[str(CSRC)],
        extra_compile_args={"cxx": ["-O3", "-std=c++17"], "nvcc": ["-O3", "-std=c++17", "-lineinfo", *sm90a]},
    )
    return [ext], {"build_ext": BuildExtension}


ext_modules, cmdclass = _cuda_extension()
setup(ext_modules=ext_modules, cmdclass={"build_py": BuildPyWithSources, **cmdclass})
