"""Test set-up: on a machine without CUDA, Triton kernels run under its interpreter, one CPU thread per process
(on a GPU machine, each pytest-xdist worker gets its share of the cores).

``@triton.jit`` reads TRITON_INTERPRET when a kernel is decorated, i.e. when the kernel module is
first imported, so it is set here, before any test imports spark3r_kernels.

The tests' tensors are tiny: an op gains nothing from a second thread, while an OpenMP pool with more
threads than free cores spin-waits at every op (a DA3-Small forward ran several times slower with two
threads than with one on a 2-core machine with one other busy process). So each process runs torch on one
thread, and the suite's parallelism comes from pytest-xdist's worker processes instead. OMP_NUM_THREADS also
reaches the subprocesses the tests start; a value set by the caller is kept.
"""

import os
import sys

import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")
    if "OMP_NUM_THREADS" not in os.environ:
        os.environ["OMP_NUM_THREADS"] = "1"
        torch.set_num_threads(1)
elif "OMP_NUM_THREADS" not in os.environ and "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    # A GPU machine's workers share its cores: each takes its share, not all of them (a CPU-side model test
    # with every worker's pool spin-waiting over all cores ran past its time limit).
    _threads = max(1, (os.cpu_count() or 1) // max(1, int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    os.environ["OMP_NUM_THREADS"] = str(_threads)
    torch.set_num_threads(_threads)

import pytest  # noqa: E402


def _patch_each_launch_once() -> None:
    """Under the interpreter, a launch patches ``triton.language`` (every builtin wrapped to run on NumPy) and
    restores it when the grid is done; but a ``@triton.jit`` helper called from the kernel patches it again on
    every call, from every program instance. Those calls find the modules already patched, wrap nothing new
    and leave nothing to restore (their scope is dropped), yet scan every module member each time: a fifth of
    the interpreter's time in the matching tests. Here a helper call skips the patch when its modules are the
    ones the running launch already patched; any other call (a launch, a helper from a module that sees
    another ``triton.language`` module) patches as before. A Triton without these internals is left alone."""
    try:
        import threading

        import triton.language as tl
        from triton.runtime import interpreter
    except ImportError:
        return
    patch_lang = getattr(interpreter, "_patch_lang", None)
    executor, scope = getattr(interpreter, "GridExecutor", None), getattr(interpreter, "_LangPatchScope", None)
    if None in (patch_lang, executor, scope) or getattr(patch_lang, "_once_per_launch", False):
        return
    grid_call = executor.__call__
    state = threading.local()  # per thread: the modules the launch in progress has patched

    def _patch_lang(fn):
        langs = {id(v) for v in fn.__globals__.values() if v is tl or v is tl.core}  # as the interpreter finds them
        patched = getattr(state, "patched", None)
        if patched is not None:  # inside a launch; its own call comes first and finds the set empty
            if patched and langs <= patched:
                return scope()  # nothing to patch, nothing to restore
            patched.update(langs)
        return patch_lang(fn)

    def _grid_call(self, *args, **kwargs):
        outer, state.patched = getattr(state, "patched", None), set()
        try:
            return grid_call(self, *args, **kwargs)
        finally:
            state.patched = outer

    _patch_lang._once_per_launch = True
    interpreter._patch_lang = _patch_lang
    executor.__call__ = _grid_call


if os.environ.get("TRITON_INTERPRET", "0") not in ("", "0"):
    _patch_each_launch_once()


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist's own hook turns "auto" into a worker count
def pytest_cmdline_main(config: pytest.Config) -> None:
    """On a CPU machine with pytest-xdist installed (the ``[test]`` extra), the suite runs on every core:
    ``-n auto --dist loadgroup`` unless the command line says ``-n`` (``-n0``: one process, e.g. for a debugger;
    ``--pdb`` also keeps one). Without pytest-xdist it runs in one process. Not an ``addopts`` entry, which
    would make ``-n`` an unknown option wherever pytest-xdist is missing. On a GPU machine the caller picks
    ``-n`` (one worker per core would put every core's tests on the one GPU at once)."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    if hasattr(config, "workerinput"):
        # A worker parses the command line again, without what is set below; it takes part in loadgroup (sends
        # each test's group) when the controller says so.
        if config.workerinput.get("spark3r_dist") == "loadgroup":
            config.option.loadgroup = True
        return
    if config.getoption("numprocesses", None) is None and not torch.cuda.is_available():
        config.option.numprocesses = "auto"
        if config.getoption("dist", "no") == "no":
            config.option.dist = "loadgroup"


@pytest.hookimpl(optionalhook=True)  # a pytest-xdist hook: absent without it
def pytest_configure_node(node) -> None:
    node.workerinput["spark3r_dist"] = node.config.getoption("dist")


@pytest.fixture(scope="session")
def device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@pytest.fixture
def no_matplotlib(monkeypatch) -> None:
    """Make ``import matplotlib`` (and every submodule) fail as on a plain ``pip install``."""
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)


@pytest.fixture(autouse=True)
def _keep_cuda_allocator_variable(monkeypatch):
    """In-process ``bench-model`` runs set PYTORCH_CUDA_ALLOC_CONF when it is unset: undo it after each test."""
    name = "PYTORCH_CUDA_ALLOC_CONF"
    # setenv records the value to restore (or its absence); delenv alone records nothing for an absent name
    monkeypatch.setenv(name, os.environ.get(name, ""))
    if not os.environ[name]:
        monkeypatch.delenv(name)
