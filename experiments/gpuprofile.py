"""What limits a jitted call on the GPU, read off a device trace rather than guessed.

`device_profile(fn, *args)` runs `fn(*args)` once under `jax.profiler.trace` and sums the device
timeline: the number of kernels (and copies) and the time the GPU was busy with at least one of
them. Busy time far below the call's wall time means the call waits on launches and the host
(latency-bound); busy time close to it means the kernels themselves are the cost, and their FLOP
rate against the chip's says whether arithmetic or memory bounds them. Given the compiled
program's HLO text, it also says which part of the model each kernel's time belongs to: the
`jax.named_scope`s of the ops that XLA fused into it, forward or backward.
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import fcntl
import glob
import os
import re
import tempfile
import time

import jax
import numpy as np

LOCK_ENV = "QTTDM_BENCH_LOCK"
BARRIER_ENV = "QTTDM_BENCH_BARRIER"  # "DIR:N"
ROW_ENV = "QTTDM_BENCH_ROW"  # the name a process arrives under (default: its pid)
BARRIER_TIMEOUT_S = 1200.0


def _barrier() -> tuple[str, int] | None:
    spec = os.environ.get(BARRIER_ENV)
    if not spec:
        return None
    path, _, count = spec.rpartition(":")
    if not path or not count.isdigit():
        raise ValueError(f"${BARRIER_ENV}={spec!r}: expected DIR:N (N processes to wait for)")
    return path, int(count)


def arrive() -> None:
    """Count this process in at $QTTDM_BENCH_BARRIER's DIR, as $QTTDM_BENCH_ROW (once however
    often it arrives; also at exit, so that one that fails or has nothing to time does not keep
    the others waiting; the lease script touches the row's name too when its command ends)."""
    if (b := _barrier()) is not None:
        os.makedirs(b[0], exist_ok=True)
        open(os.path.join(b[0], os.environ.get(ROW_ENV) or str(os.getpid())), "a").close()


def _arrive_at_exit() -> None:
    with contextlib.suppress(ValueError, OSError):  # a malformed barrier was named in gpu_turn
        arrive()


@contextlib.contextmanager
def gpu_turn():
    """Time inside this. Benchmarks started side by side on one machine compile at once; with
    $QTTDM_BENCH_BARRIER=DIR:N each first waits until all N have compiled (a compile beside a
    timed call slows it: BENCHMARKS.md), then they take turns on the card under the file lock
    $QTTDM_BENCH_LOCK."""
    if (b := _barrier()) is not None:
        arrive()
        t0 = time.monotonic()
        while len(os.listdir(b[0])) < b[1]:
            if time.monotonic() - t0 > BARRIER_TIMEOUT_S:
                print(f"gpu_turn: {len(os.listdir(b[0]))} of {b[1]} processes at the barrier "
                      f"after {BARRIER_TIMEOUT_S:.0f} s: timing anyway", flush=True)
                break
            time.sleep(0.5)
    path = os.environ.get(LOCK_ENV)
    if not path:
        yield
        return
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


if os.environ.get(BARRIER_ENV):
    atexit.register(_arrive_at_exit)


def compiled(fn, *args):
    """(`fn` compiled for `args`, seconds the compile took): compiled ahead, beside other
    benchmarks, and then timed in its turn on the card."""
    t0 = time.perf_counter()
    out = jax.jit(fn).lower(*args).compile()
    return out, time.perf_counter() - t0


def timed(fn, *args, repeats: int = 3, warmups: int = 2) -> float:
    """The median seconds of `repeats` calls after `warmups` untimed ones (the first call after
    a compile runs slower), all in their turn on the card (`gpu_turn`)."""
    times = []
    with gpu_turn():
        for _ in range(warmups):
            jax.block_until_ready(fn(*args))
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _key(name: str) -> str:
    """A kernel's or HLO instruction's name as both spell it (XLA names a fusion's kernel after
    the instruction, with '_' for '.')."""
    return name.lstrip("%").replace(".", "_")


_WRAPPED = re.compile(r"^\w+\((.*)\)$")
_NOT_SCOPES = {"main", "while", "body", "cond", "checkpoint", "remat", "pjit", "closed_call",
               "scan", "fori_loop", "eval_jaxpr"}


def scope_of(op_name: str) -> str:
    """'tdm_step/attention [backward]' from an op's metadata op_name such as
    'jit(update)/transpose(jvp(tdm_step))/attention/dot_general': the named scopes, each
    unwrapped from the transformations around it, without the jitted function's name, the
    loop bodies and the primitive."""
    scopes = []
    for part in op_name.split("/")[1:-1]:
        while (m := _WRAPPED.match(part)):
            part = m.group(1)
        if "->" in part:  # an einsum's subscripts: the op, not a scope
            continue
        if part and part not in _NOT_SCOPES and (not scopes or scopes[-1] != part):
            scopes.append(part)
    side = "backward" if "transpose(" in op_name else "forward"
    return f"{'/'.join(scopes) or '(unscoped)'} [{side}]"


def hlo_scopes(hlo_text: str) -> dict[str, str]:
    """Instruction name (`_key`) -> the scope that most of its ops belong to, for every
    instruction of an optimised HLO module's text (a fusion counts the ops it calls)."""
    comp_ops: dict[str, list[str]] = collections.defaultdict(list)  # computation -> op_names
    calls: dict[str, list[str]] = {}  # instruction -> called computations
    own: dict[str, str] = {}  # instruction -> its own op_name
    comp = None
    for line in hlo_text.splitlines():
        s = line.strip()
        head = re.match(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{$", s)
        if head and " = " not in s.split("{")[0]:
            comp = head.group(1)
            continue
        m = re.match(r"^(?:ROOT\s+)?%?([\w.\-]+)\s*=", s)
        if not m:
            continue
        name = _key(m.group(1))
        op = re.search(r'op_name="([^"]*)"', s)
        if op:
            own[name] = op.group(1)
            if comp is not None:
                comp_ops[comp].append(op.group(1))
        called = re.findall(r"(?:calls|to_apply|body|condition)=%?([\w.\-]+)", s)
        if called:
            calls[name] = called

    out = {}
    for name in set(own) | set(calls):
        # the ops of the computations it calls (a fusion's body), else its own
        ops = [op for c in dict.fromkeys(calls.get(name, [])) for op in comp_ops.get(c, [])]
        ops = ops or ([own[name]] if name in own else [])
        if ops:
            out[name] = collections.Counter(map(scope_of, ops)).most_common(1)[0][0]
    return out


def per_call(by_scope: list[dict], calls: int) -> list[dict]:
    """`by_scope` of a traced call that made `calls` decisions or updates, per decision or
    update."""
    return [dict(r, kernels=r["kernels"] / calls, ms=r["ms"] / calls) for r in by_scope]


def device_profile(fn, *args, hlo_text: str | None = None) -> dict:
    """{"wall_ms", "kernels", "busy_ms", "mean_kernel_us", "top_kernels"}, and with `hlo_text`
    (the compiled program's `as_text()`) "by_scope": GPU milliseconds per named scope and pass;
    empty off-GPU."""
    with tempfile.TemporaryDirectory() as d:
        with gpu_turn():  # the card's turn for the calls only, not for reading the trace
            jax.block_until_ready(fn(*args))  # compiled and warm
            with jax.profiler.trace(d):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*args))
                wall = time.perf_counter() - t0
        files = glob.glob(f"{d}/**/*.xplane.pb", recursive=True)
        if not files:
            return {}
        data = jax.profiler.ProfileData.from_file(files[-1])
        spans, by_name = [], {}
        for plane in data.planes:
            if not plane.name.startswith("/device:GPU"):
                continue
            for line in plane.lines:
                if not line.name.startswith("Stream"):
                    continue
                for e in line.events:
                    spans.append((e.start_ns, e.start_ns + e.duration_ns))
                    # a library kernel (cuBLAS) serves many instructions: one entry each
                    op = dict(e.stats).get("hlo_op") or e.name
                    n, t = by_name.get((e.name, op), (0, 0.0))
                    by_name[(e.name, op)] = (n + 1, t + e.duration_ns)
    if not spans:
        return {}
    spans.sort()
    busy, end = 0.0, spans[0][0]
    for s, e in spans:  # the length of the union of the spans
        busy += max(0, e - max(s, end))
        end = max(end, e)
    scopes = hlo_scopes(hlo_text) if hlo_text else {}

    def scope(kernel: str, op: str) -> str:
        return scopes.get(_key(op)) or scopes.get(_key(kernel)) or "(not in the HLO)"

    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])
    out = {"wall_ms": 1e3 * wall, "kernels": len(spans), "busy_ms": busy / 1e6,
           "mean_kernel_us": sum(e - s for s, e in spans) / 1e3 / len(spans),
           "top_kernels": [{"name": k[:120], "count": n, "ms": t / 1e6,
                            **({"scope": scope(k, op)} if scopes else {})}
                           for (k, op), (n, t) in ranked[:30]]}
    if scopes:
        per: dict[str, list] = collections.defaultdict(lambda: [0, 0.0])
        for (k, op), (n, t) in by_name.items():
            per[scope(k, op)][0] += n
            per[scope(k, op)][1] += t / 1e6
        out["by_scope"] = [{"scope": s, "kernels": n, "ms": ms}
                           for s, (n, ms) in sorted(per.items(), key=lambda kv: -kv[1][1])]
    return out
