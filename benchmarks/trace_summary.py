"""Summarise the device side of a jax.profiler Perfetto trace:

    python benchmarks/trace_summary.py TRACE_DIR_OR_FILE [N]

Prints, per device lane (a stream's kernels, or a row of XLA ops/modules): its events, the span
from the first event's start to the last one's end, the time at least one event ran (busy; for
the rest of the span the device waited on the host: launches, syncs), and the N event names that
took the most time.
"""

import collections
import glob
import gzip
import json
import os
import sys


def load(path: str) -> dict:
    if not os.path.exists(path):
        raise SystemExit(f"trace_summary.py: error: {path} does not exist")
    if os.path.isdir(path):
        found = sorted(glob.glob(os.path.join(path, "**", "*.trace.json.gz"), recursive=True), key=os.path.getmtime)
        if not found:
            raise SystemExit(f"trace_summary.py: error: no *.trace.json.gz under {path}")
        path = found[-1]
    with gzip.open(path, "rt") as f:
        return json.load(f)


def busy_time(intervals) -> float:
    """Length of the union of [start, end) intervals."""
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if s > end:
            total, end = total + e - s, e
        elif e > end:
            total, end = total + e - end, e
    return total


def summarise(trace: dict, top: int) -> str:
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {
        (e["pid"], e["tid"]): e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "thread_name"
    }
    lanes = collections.defaultdict(list)  # one line per device stream (kernels) or op/module row
    for e in events:
        if e.get("ph") == "X" and "dur" in e and any(k in str(procs.get(e.get("pid"), "")) for k in ("GPU", "TPU")):
            lanes[(e["pid"], e.get("tid"))].append(e)
    lines = []
    for (pid, tid), evs in sorted(lanes.items(), key=lambda kv: -len(kv[1])):
        iv = [(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in evs]
        span = max(e for _, e in iv) - min(s for s, _ in iv)
        busy = busy_time(iv)
        lines.append(
            f"{procs[pid]} / {threads.get((pid, tid), tid)}: {len(evs)} events, span {span / 1e3:.2f} ms, "
            f"busy {busy / 1e3:.2f} ms ({100 * busy / max(span, 1e-9):.0f}%), "
            f"mean event {sum(e - s for s, e in iv) / len(iv):.1f} us"
        )
        by = collections.defaultdict(lambda: [0.0, 0])
        for e in evs:
            by[e["name"]][0] += float(e["dur"])
            by[e["name"]][1] += 1
        for name, (dur, n) in sorted(by.items(), key=lambda kv: -kv[1][0])[:top]:
            lines.append(f"  {dur / 1e3:9.2f} ms {n:7d} x  {name[:110]}")
    return "\n".join(lines) or "no device events in this trace"


if __name__ == "__main__":
    print(summarise(load(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 15))
