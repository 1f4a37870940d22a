"""One benchmark harness: timing, FLOP and byte counts, measured ceilings, CSV rows and a PNG plot.

Used by ``python -m spark3r_kernels bench``, the scripts in ``bench/`` and the demo. Times are medians
of CUDA-event timings on GPUs (``triton.testing.do_bench`` when Triton is installed, else an equivalent
event loop) and of wall-clock loops on CPUs. Plots need matplotlib, which is optional: without it the
commands write their CSV and say how to get the PNG (:func:`matplotlib_available`, :data:`PLOT_INSTALL_HINT`).
"""

from __future__ import annotations

import csv
import datetime as _dt
import importlib
import math
import os
import platform
import statistics
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

__all__ = [
    "PLOT_INSTALL_HINT",
    "Ceilings",
    "ResultRow",
    "Spans",
    "agg_figure",
    "append_csv",
    "attention_flops",
    "device_name",
    "environment",
    "hang_guard",
    "matching_flops",
    "matplotlib_available",
    "measure_ceilings",
    "peak_extra_gib",
    "plot_time_vs_frames",
    "plots_skipped",
    "sdpa_with",
    "time_ms",
]

PLOT_INSTALL_HINT = 'pip install matplotlib  (or: pip install "spark3r_kernels[plot]")'


def matplotlib_available() -> bool:
    """Whether matplotlib can be imported. It is an optional dependency (the ``plot`` extra): the commands
    compute and write every number to CSV without it and only skip the PNG files."""
    try:
        importlib.import_module("matplotlib")
    except ImportError:
        return False
    return True


def plots_skipped(paths: list[str | Path]) -> str:
    """The line a command prints instead of writing ``paths`` when matplotlib is missing."""
    names = ", ".join(str(p) for p in paths)
    return f"matplotlib is not installed: skipped {names} (every number is in the CSV). For plots: {PLOT_INSTALL_HINT}"


def agg_figure(figsize: tuple[float, float]):
    """A ``matplotlib.figure.Figure`` on the Agg canvas (needs matplotlib; see :func:`matplotlib_available`).

    The object API, no pyplot: the caller's matplotlib backend and pyplot's figure list stay untouched, and the
    figure is freed with its last reference (no ``plt.close``).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def device_name(device: torch.device | str) -> str:
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {os.cpu_count()} threads)"


def environment(device: torch.device | str) -> dict[str, str]:
    """Card, versions and date: written next to every number."""
    env = {
        "card": device_name(device),
        "torch": torch.__version__,
        "cuda": torch.version.cuda or "-",
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }
    try:
        import triton

        env["triton"] = triton.__version__
    except ImportError:  # the reference backend runs without Triton (an optional extra)
        env["triton"] = "-"
    return env


def time_ms(fn: Callable[[], object], *, device: torch.device | str, warmup: int = 3, rep: int = 10) -> float:
    """Median time of ``fn()`` in milliseconds (after warm-up).

    On CUDA: ``triton.testing.do_bench`` (CUDA events, L2 flushed; :func:`_event_bench` when Triton is not
    installed) for ordinary ops; ops slower than 50 ms (dense attention over long videos) are timed as the
    median of 3 event-timed calls after one warm-up call instead, so a 20 s call is not repeated for seconds
    of "rep" budget.
    """
    device = torch.device(device)
    if device.type == "cuda":
        fn()
        torch.cuda.synchronize(device)
        first = _event_ms(fn)
        if first > 50.0:
            return statistics.median([first, _event_ms(fn), _event_ms(fn)])
        try:
            import triton.testing
        except ImportError:
            return _event_bench(fn, first_ms=first)
        return float(triton.testing.do_bench(fn, warmup=25, rep=100, return_mode="median"))
    for _ in range(warmup - 1):  # median_ms makes the last warm-up call
        fn()
    return median_ms(fn, reps=rep, device=device)


def median_ms(fn: Callable[[], object], *, reps: int, device: torch.device | str) -> float:
    """Median of ``reps`` timed calls of ``fn()`` in milliseconds, after one warm-up call: CUDA events on
    CUDA, the wall clock elsewhere. A fixed count, for ops too slow for :func:`time_ms`'s time budget (and for
    scripts that time the same op under several settings alike)."""
    device = torch.device(device)
    fn()
    if device.type != "cuda":
        samples = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            samples.append((time.perf_counter() - t0) * 1e3)
        return statistics.median(samples)
    torch.cuda.synchronize(device)
    return statistics.median(_event_ms(fn) for _ in range(reps))


def _event_ms(fn: Callable[[], object]) -> float:
    """Milliseconds of one ``fn()`` between two CUDA events on the current stream (waits for it)."""
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    fn()
    end.record()
    end.synchronize()
    return start.elapsed_time(end)


def _event_bench(fn: Callable[[], object], *, first_ms: float, rep_ms: float = 100.0) -> float:
    """Median of CUDA-event-timed calls filling about ``rep_ms``, with L2 flushed before each call (what
    ``triton.testing.do_bench`` does), for machines without Triton."""
    flush = torch.empty(256 << 20, dtype=torch.int8, device="cuda")
    n = max(5, min(1000, int(rep_ms / max(first_ms, 1e-3))))
    starts = [torch.cuda.Event(enable_timing=True) for _ in range(n)]
    ends = [torch.cuda.Event(enable_timing=True) for _ in range(n)]
    for i in range(n):
        flush.zero_()
        starts[i].record()
        fn()
        ends[i].record()
    torch.cuda.synchronize()
    return statistics.median(s.elapsed_time(e) for s, e in zip(starts, ends, strict=True))


HANG_EXIT_CODE = 3


@contextmanager
def hang_guard(seconds: float, what: str, on_hang: Callable[[], object] = lambda: None) -> Iterator[None]:
    """Ends the process if the block has not finished after ``seconds``, after reporting what was measured.

    A GPU kernel that never finishes (a deadlocked barrier) blocks the main thread inside a CUDA synchronize,
    where neither an exception nor a SIGINT from a time box reaches it: the box then kills the process and the
    results gathered so far are lost. The guard's watchdog thread still runs, since CUDA waits release the
    GIL: it prints a ``[hang]`` line, calls ``on_hang`` (write the table and the JSON) and exits with code
    :data:`HANG_EXIT_CODE`. The next process gets a fresh CUDA context. Keep compiles out of the block (time
    the call after its first launch) so that ``seconds`` bounds the GPU work alone.
    """
    if seconds <= 0:
        raise ValueError(f"hang_guard: seconds must be positive, got {seconds!r}")
    finished = threading.Event()

    def watch() -> None:
        if finished.wait(seconds):
            return
        print(f"[hang] {what}: not finished after {seconds:.0f} s; reporting and ending the process", flush=True)
        try:
            on_hang()
        except BaseException as e:  # SystemExit from a report that found failures included
            print(f"[hang] report: {type(e).__name__}: {e}", flush=True)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(HANG_EXIT_CODE)

    watchdog = threading.Thread(target=watch, name=f"hang_guard({what})", daemon=True)
    watchdog.start()
    try:
        yield
    finally:
        finished.set()


class Spans:
    """Named time spans: CUDA events around them on a CUDA device (summed after a sync), the wall clock
    elsewhere. ``start(name)`` / ``stop(name)`` nest per name; ``ms(name)`` sums the closed ones."""

    def __init__(self, device: torch.device | str) -> None:
        self.device = torch.device(device)
        self._open: dict[str, list] = {}
        self._done: dict[str, list] = {}

    def _mark(self):
        if self.device.type == "cuda":
            event = torch.cuda.Event(enable_timing=True)
            event.record()
            return event
        return time.perf_counter()

    def start(self, name: str) -> None:
        self._open.setdefault(name, []).append(self._mark())

    def stop(self, name: str) -> None:
        if self._open.get(name):
            self._done.setdefault(name, []).append((self._open[name].pop(), self._mark()))

    def ms(self, name: str) -> float | None:
        """Milliseconds in the closed spans of ``name``; None when there are none."""
        spans = self._done.get(name)
        if not spans:
            return None
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            return sum(s.elapsed_time(e) for s, e in spans)
        return 1e3 * sum(e - s for s, e in spans)

    def clear(self) -> None:
        self._open.clear()
        self._done.clear()


def sdpa_with(name: str) -> Callable[..., torch.Tensor]:
    """``F.scaled_dot_product_attention`` run by one of torch's SDPA backends: ``"cudnn"``, ``"flash"`` or
    ``"math"`` (the anchors the op table and the GPU scripts compare against)."""
    import torch.nn.functional as F
    from torch.nn.attention import SDPBackend, sdpa_kernel

    kind = {"cudnn": SDPBackend.CUDNN_ATTENTION, "flash": SDPBackend.FLASH_ATTENTION, "math": SDPBackend.MATH}[name]

    def run(q, k, v, **kwargs):
        with sdpa_kernel(kind):
            return F.scaled_dot_product_attention(q, k, v, **kwargs)

    return run


def peak_extra_gib(fn: Callable[[], object], device: torch.device | str, keep_bytes: int = 0) -> float:
    """GiB allocated at the peak of ``fn()`` beyond what was allocated before it, minus ``keep_bytes`` (the
    outputs it returns); NaN off CUDA, without running ``fn``."""
    device = torch.device(device)
    if device.type != "cuda":
        return float("nan")
    torch.cuda.synchronize(device)
    start = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    out = fn()
    torch.cuda.synchronize(device)
    peak = torch.cuda.max_memory_allocated(device) - start
    del out
    return (peak - keep_bytes) / 2**30


def attention_flops(batch: int, heads: int, q_len: int, kv_len: int, head_dim: int) -> float:
    """Two matmuls of ``2 * Lq * Lkv * D`` each, per (batch, head)."""
    return 4.0 * batch * heads * q_len * kv_len * head_dim


def matching_flops(layout, batch: int, channels: int) -> float:
    """``2 * sum_g n_src_g * n_dst_g * C``: the similarity products of grouped matching."""
    so, do = layout.src_offsets_host, layout.dst_offsets_host
    pairs = sum((so[g + 1] - so[g]) * (do[g + 1] - do[g]) for g in range(layout.num_groups))
    return 2.0 * batch * pairs * channels


@dataclass
class Ceilings:
    matmul_tflops: float
    copy_gbps: float


def measure_ceilings(device: torch.device | str, dtype: torch.dtype = torch.bfloat16) -> Ceilings:
    """Measured matmul rate (TF/s, random data) and device-to-device copy bandwidth (GB/s, read+write)."""
    device = torch.device(device)
    n = 8192 if device.type == "cuda" else 1024
    dt = dtype if device.type == "cuda" else torch.float32
    a = torch.randn(n, n, device=device, dtype=dt)
    b = torch.randn(n, n, device=device, dtype=dt)
    t = time_ms(lambda: a @ b, device=device)
    numel = (1 << 30) // 2 if device.type == "cuda" else 1 << 24
    src = torch.randn(numel, device=device, dtype=torch.float16)
    dst = torch.empty_like(src)
    t_copy = time_ms(lambda: dst.copy_(src), device=device)
    return Ceilings(2 * n**3 / t / 1e9, 2 * src.numel() * src.element_size() / t_copy / 1e6)


@dataclass
class ResultRow:
    """One timed thing; ``extra`` holds free-form columns."""

    op: str
    impl: str
    frames: int
    r_q: int
    r_kv: int
    ms: float
    tflops: float = float("nan")
    gbps: float = float("nan")
    peak_extra_gib: float = float("nan")
    note: str = ""
    extra: dict = field(default_factory=dict)


def append_csv(path: str | Path, rows: list[ResultRow], env: dict[str, str]) -> None:
    """Append rows (with the environment columns) to a CSV, writing the header once."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    records = []
    for r in rows:
        d = asdict(r)
        d.update(d.pop("extra"))
        d.update(env)
        records.append(d)
    if not records:
        return
    keys = list(dict.fromkeys(k for rec in records for k in rec))
    exists = path.exists() and path.stat().st_size > 0
    if exists:
        with path.open() as f:
            header = next(csv.reader(f), [])
        keys = header + [k for k in keys if k not in header]
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        if not exists:
            writer.writeheader()
        writer.writerows(records)


def plot_time_vs_frames(rows: list[ResultRow], path: str | Path, title: str) -> None:
    """Log-log time vs frames, one line per ``impl`` of the end-to-end op (needs matplotlib)."""
    fig = agg_figure((6.4, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    for impl in dict.fromkeys(r.impl for r in rows):
        pts = sorted((r.frames, r.ms) for r in rows if r.impl == impl and math.isfinite(r.ms))
        if pts:
            ax.plot(*zip(*pts, strict=True), marker="o", label=impl)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("frames S")
    ax.set_ylabel("time per global-attention layer (ms)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
