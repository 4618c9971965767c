"""What limits a jitted call on the GPU, read off a device trace rather than guessed.

`device_profile(fn, *args)` runs `fn(*args)` once under `jax.profiler.trace` and sums the device
timeline: the number of kernels (and copies) and the time the GPU was busy with at least one of
them. Busy time far below the call's wall time means the call waits on launches and the host
(latency-bound); busy time close to it means the kernels themselves are the cost, and their FLOP
rate against the chip's says whether arithmetic or memory bounds them.
"""

from __future__ import annotations

import glob
import tempfile
import time

import jax


def device_profile(fn, *args) -> dict:
    """{"wall_ms", "kernels", "busy_ms", "mean_kernel_us", "top_kernels"}; empty off-GPU."""
    jax.block_until_ready(fn(*args))  # compiled and warm
    with tempfile.TemporaryDirectory() as d:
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
                    n, t = by_name.get(e.name, (0, 0.0))
                    by_name[e.name] = (n + 1, t + e.duration_ns)
    if not spans:
        return {}
    spans.sort()
    busy, end = 0.0, spans[0][0]
    for s, e in spans:  # the length of the union of the spans
        busy += max(0, e - max(s, end))
        end = max(end, e)
    return {"wall_ms": 1e3 * wall, "kernels": len(spans), "busy_ms": busy / 1e6,
            "mean_kernel_us": sum(e - s for s, e in spans) / 1e3 / len(spans),
            "top_kernels": [{"name": k[:120], "count": n, "ms": t / 1e6} for k, (n, t)
                            in sorted(by_name.items(), key=lambda kv: -kv[1][1])[:20]]}
