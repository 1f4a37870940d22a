"""Compiling the Triton kernels for sm_90 ahead of time on a machine without a GPU: tests of the compiled path,
which the interpreter never runs.

Under ``TRITON_INTERPRET=1`` a kernel is not a compilable object, so a test hands a script to :func:`run`, which
runs it in a subprocess without the interpreter and returns the JSON of its last output line. The scripts
import this module for the common steps: :func:`compile_sm90` (Triton's own compiler, sm_90 target),
:func:`report` (ptxas' register and spill report and the SASS opcode counts) and :func:`launch_key` (the key
``JITFunction.run`` looks its compiled kernels up by, from Triton's binder on meta tensors).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile

_HERE = os.path.dirname(os.path.abspath(__file__))
# The last error when this Triton cannot compile, disassemble or bind ahead of time (an API it lacks, no
# cuobjdump): the test is skipped. Any other failure (a kernel that does not compile) fails it.
_UNSUPPORTED = ("ImportError", "ModuleNotFoundError", "AttributeError: module 'triton", "FileNotFoundError")


def run(script: str, *args: str) -> object:
    """The JSON of the last stdout line of ``script`` run with ``args``, without ``TRITON_INTERPRET``."""
    import pytest

    pytest.importorskip("triton.backends.nvidia")
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env["PYTHONPATH"] = os.pathsep.join([_HERE, env.get("PYTHONPATH", "")])
    res = subprocess.run([sys.executable, "-c", script, *args], env=env, capture_output=True, text=True)
    last = res.stderr.strip().splitlines()[-1] if res.stderr.strip() else ""
    if res.returncode != 0 and last.startswith(_UNSUPPORTED):
        pytest.skip(f"this Triton cannot compile, disassemble or bind ahead of time: {res.stderr[-300:]}")
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


_EACH = r"""
import contextlib, io, json, sys, traceback
code = compile(sys.argv[1], "<aot script>", "exec")
results = []
for args in json.loads(sys.argv[2]):
    sys.argv, out = ["-c", *args], io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            exec(code, {"__name__": "__main__"})
        results.append({"out": out.getvalue()})
    except Exception:
        results.append({"error": traceback.format_exc()})
print(json.dumps(results))
"""


def run_each(script: str, arg_lists: list[list[str]]) -> list:
    """:func:`run` of ``script`` once per argument list, all in one subprocess: the interpreter start, the imports
    and Triton's compiler set-up are paid once. Entry i is the JSON of run i's last output line; a run that raised
    gives an exception (``AssertionError`` with its traceback, or ``pytest.skip`` where this Triton lacks an API),
    raised by :func:`unpack` in the test that reads it, so that one failing case leaves the others' results."""
    return run(_EACH, script, json.dumps(arg_lists))


def unpack(entry: dict) -> object:
    """One entry of :func:`run_each`: its JSON, or the failure of that run (see there)."""
    import pytest

    if "error" in entry:
        last = entry["error"].strip().splitlines()[-1]
        if last.startswith(_UNSUPPORTED):
            pytest.skip(f"this Triton cannot compile, disassemble or bind ahead of time: {entry['error'][-300:]}")
        raise AssertionError(entry["error"][-3000:])
    return json.loads(entry["out"].strip().splitlines()[-1])


def compile_sm90(fn, signature: dict, constexprs: dict, aligned, **options):
    """``fn`` compiled for sm_90; the arguments named in ``aligned`` are declared 16-divisible (as the
    launcher's aligned tensors and strides are specialized)."""
    import triton
    from triton.backends.compiler import GPUTarget
    from triton.compiler import ASTSource

    attrs = {(fn.arg_names.index(n),): [["tt.divisibility", 16]] for n in aligned}
    src = ASTSource(fn=fn, signature=signature, constexprs=constexprs, attrs=attrs)
    return triton.compile(src, target=GPUTarget("cuda", 90, 32), options=options)


def report(kernel) -> dict:
    """Registers, stack and local bytes (spills) from ptxas, shared memory, the count of every SASS opcode
    (``ops``), the wgmma issue/wait order (``wgmma``) and the instruction count of every loop, longest first
    (``loops``; a loop that spins on a barrier counts too) of a compiled kernel."""
    import triton

    tool = os.path.join(os.path.dirname(triton.backends.nvidia.__file__), "bin", "cuobjdump")
    with tempfile.NamedTemporaryFile(suffix=".cubin", delete=False) as f:
        f.write(kernel.asm["cubin"])
    try:
        usage = subprocess.run([tool, "--dump-resource-usage", f.name], capture_output=True, text=True).stdout
        sass = subprocess.run([tool, "--dump-sass", f.name], capture_output=True, text=True).stdout
    finally:
        os.unlink(f.name)
    usage = dict(w.split(":") for w in usage.split() if w.startswith(("REG:", "STACK:", "LOCAL:")))
    # The wgmma issue order: "H" per HGMMA, "w" per wait on the wgmma group (a wait after every H: serialized).
    wgmma = "".join(
        "H" if "HGMMA" in line else "w" for line in sass.splitlines() if "HGMMA" in line or "WARPGROUP.DEPBAR" in line
    )
    ops: dict[str, int] = {}
    for op in re.findall(r"/\*[0-9a-f]{4}\*/\s+(?:@!?U?P\w+\s+)?([A-Z][A-Z0-9_]*)", sass):
        ops[op] = ops.get(op, 0) + 1
    # Loops: a branch back to an earlier address closes one; its length in instructions (16 bytes each).
    loops = sorted(
        (int(at, 16) - int(to, 16)) // 16 + 1
        for at, to in re.findall(r"/\*([0-9a-f]{4,})\*/\s+(?:@!?U?P\w+\s+)?BRA\S*\s+(?:`\()?0x([0-9a-f]+)", sass)
        if int(to, 16) < int(at, 16)
    )[::-1]
    return {
        "regs": int(usage["REG"]),
        "stack": int(usage["STACK"]),
        "local": int(usage.get("LOCAL", 0)),
        "smem": kernel.metadata.shared,
        "ops": ops,
        "wgmma": wgmma,
        "loops": loops,
    }


def launch_key(fn, args: tuple, kwargs: dict) -> str:
    """The compiled-kernel cache key of launching ``fn`` with these arguments on sm_90 (no GPU needed)."""
    from triton.backends.compiler import GPUTarget
    from triton.compiler import make_backend
    from triton.runtime.jit import compute_cache_key, create_function_from_signature

    binder = create_function_from_signature(fn.signature, fn.params, make_backend(GPUTarget("cuda", 90, 32)))
    _, specialization, options = binder(*args, **kwargs)
    return str(compute_cache_key({}, specialization, options))


def sass(kernel) -> str:
    """The SASS text of a compiled kernel (cuobjdump)."""
    import triton

    tool = os.path.join(os.path.dirname(triton.backends.nvidia.__file__), "bin", "cuobjdump")
    with tempfile.NamedTemporaryFile(suffix=".cubin", delete=False) as f:
        f.write(kernel.asm["cubin"])
    try:
        return subprocess.run([tool, "--dump-sass", f.name], capture_output=True, text=True).stdout
    finally:
        os.unlink(f.name)


def wgmma_loops(kernel, by_opcode: bool = False) -> list[dict]:
    """The opcode counts of every loop that issues wgmma and does not resize registers (the consumers' loops of a
    warp-specialized kernel; the partitions' dispatch loop resizes them), in address order. ``by_opcode``: count
    ``HGMMA.64x256x16.F32.BF16`` as ``HGMMA`` (modifiers dropped)."""
    ins = [(int(a, 16), t) for a, t in re.findall(r"/\*([0-9a-f]{4,})\*/\s+(.*?);", sass(kernel))]
    loops = []
    for at, t in ins:
        m = re.match(r"(?:@!?U?P\w+\s+)?BRA\S*\s+(?:`\()?0x([0-9a-f]+)", t)
        if m and int(m.group(1), 16) < at:
            body = [x for a, x in ins if int(m.group(1), 16) <= a <= at]
            if any("HGMMA" in x for x in body) and not any("USETMAXREG" in x for x in body):
                ops: dict[str, int] = {}
                for x in body:
                    op = re.sub(r"^@!?U?P\w+\s+", "", x).split()[0]
                    op = op.split(".")[0] if by_opcode else op
                    ops[op] = ops.get(op, 0) + 1
                loops.append(ops)
    return loops


def setmaxnreg(kernel) -> list[list[str]]:
    """Each register resize of a warp-specialized kernel, in order: ``[kind, count]``, e.g. ``["DEALLOC", "0x18"]``."""
    return [list(m) for m in re.findall(r"USETMAXREG\.(\w+)\.CTAPOOL (?:UP\d, )?(0x[0-9a-f]+)", sass(kernel))]


def barrier_protocol(kernel) -> dict:
    """The mbarrier protocol of a compiled kernel, from its PTX: ``init`` counts each arrival count the barriers
    are created with (``{"2": 4}``: four barriers expect two arrivals), ``arrive`` counts each kind of arrival
    by which threads execute it: ``"arrive: one per warpgroup"`` (predicated on ``tid % 128 == 0``), ``"...:
    one per warp"`` (``tid % 32 == 0``), ``"...: never"`` (a predicate folded to false), ``"...: all"`` (no
    predicate), ``"...: unknown ..."`` (a predicate this parser cannot trace). Kinds: ``arrive``,
    ``expect_tx`` (the TMA producer's) and ``cp.async`` (``cp.async.mbarrier.arrive.noinc``: one per thread).

    A warp-specialized kernel hangs or races when a barrier's arrival count is not the number of arrivals each
    phase gets; Gluon's ``mbarrier.arrive`` counts once per warpgroup only because its lowering predicates the
    arrive to one thread, which these counts pin down where no GPU runs."""
    lines = kernel.asm["ptx"].splitlines()
    init: dict[str, int] = {}
    for count in re.findall(r"mbarrier\.init\.shared(?:::cta)?\.b64\s+\[[^\]]*\],\s*(\d+)", kernel.asm["ptx"]):
        init[count] = init.get(count, 0) + 1
    arrive: dict[str, int] = {}
    for i, line in enumerate(lines):
        m = re.match(r"\s*(@!?%p\d+\s+)?(cp\.async\.)?mbarrier\.arrive(\.expect_tx)?", line)
        if not m:
            continue
        kind = "cp.async" if m.group(2) else "expect_tx" if m.group(3) else "arrive"
        key = f"{kind}: {_arriving_threads(lines, i, (m.group(1) or '').strip())}"
        arrive[key] = arrive.get(key, 0) + 1
    return {"init": init, "arrive": arrive}


def _definition(lines: list[str], before: int, reg: str) -> tuple[int, str, list[str]] | None:
    """The last instruction before line ``before`` that writes ``reg``: (line, opcode, source operands)."""
    pattern = re.compile(r"\s*([a-z][\w.:]*)\s+" + re.escape(reg) + r",\s*(.*);")
    for j in range(before - 1, -1, -1):
        m = pattern.match(lines[j])
        if m:
            return j, m.group(1), [a.strip() for a in m.group(2).split(",")]
    return None


def _arriving_threads(lines: list[str], at: int, predicate: str) -> str:
    if not predicate:
        return "all"
    if predicate.startswith("@!"):
        return f"unknown (negated {predicate})"
    d = _definition(lines, at, predicate[1:])
    if d is None:
        return f"unknown ({predicate} has no definition)"
    j, op, args = d
    if op == "mov.pred" and args == ["0"]:
        return "never"
    if not (op.startswith("setp.eq.") and len(args) == 2 and args[1] == "0"):
        return f"unknown ({op} {', '.join(args)})"
    return _thread_mask(lines, j, args[0])


def _thread_mask(lines: list[str], at: int, reg: str) -> str:
    """Which threads have ``reg == 0``: ``reg`` is ``tid % 128`` or ``tid % 32``, or ORs one with a condition."""
    tid = _tid_register(lines)
    d = _definition(lines, at, reg)
    if d is None:
        return f"unknown ({reg} has no definition)"
    j, op, args = d
    if op == "and.b32" and args[0] == tid and args[1] in ("127", "31"):
        return "one per warpgroup" if args[1] == "127" else "one per warp"
    if op == "or.b32":
        for arg in args:
            scope = _thread_mask(lines, j, arg)
            if scope.startswith("one per"):
                return scope
    return f"unknown ({op} {', '.join(args)})"


def _tid_register(lines: list[str]) -> str:
    for line in lines:
        m = re.match(r"\s*mov\.u32\s+(%r\d+),\s*%tid\.x;", line)
        if m:
            return m.group(1)
    return "%tid.x"
