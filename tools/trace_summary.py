"""Summarize a `jax.profiler` trace: the kernels of the device streams, by name and by kind, with their share.

    python tools/trace_summary.py /tmp/trace --calls 20            # the newest trace under the directory
    python tools/trace_summary.py trace.json.gz --top 25 --out summary.md

`tools/bench_backbone.py --profile DIR` writes such a trace around `--profile-calls` calls of its one-call path and
prints this summary. The trace is the perfetto / Chrome JSON the profiler writes (`create_perfetto_trace=True`):
complete events ("ph": "X") with a duration in microseconds, grouped into processes (a GPU is "/device:GPU:0")
and threads (its CUDA streams are "Stream #..."). Other threads of a device process (XLA Ops, XLA Modules, name
scopes) repeat the same time under HLO names and are left out, so a kernel is counted once.

What it answers for the inference fast path: how many kernels one call launches (the launch-bound denoise steps),
how much of the device time is matmuls against fusions, copies and attention, and which kernels dominate.
Runs anywhere (numpy-free; a CPU trace has no device process: `--process '/host:CPU' --thread .` reads its thunks).
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import sys
from pathlib import Path

KINDS = (  # first match wins; the names are cuBLAS / CUTLASS / cuDNN / XLA kernel names
    ("attention (cuDNN / fmha)", re.compile(r"cudnn|fmha|flash|attention", re.I)),
    ("matmul (cuBLAS / CUTLASS / Triton gemm)", re.compile(r"gemm|xmma|cutlass|cublas|matmul|dot|wgmma", re.I)),
    ("copy / memset", re.compile(r"memcpy|memset|copy|transpose", re.I)),
    ("reduction / softmax fusion", re.compile(r"reduce|softmax", re.I)),
    ("elementwise / other fusion", re.compile(r"fusion|loop_|input_|kernel", re.I)),
)


# threads of a device process that repeat the kernels' time under HLO / framework names
HLO_VIEWS = re.compile(r"XLA Ops|XLA Modules|TensorFlow|Framework|Steps|Source|Name Scope", re.I)


def find_trace(path: Path) -> Path:
    """The trace file itself, or the newest perfetto trace under a directory."""
    if path.is_file():
        return path
    found = sorted(path.rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        found = sorted(path.rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz or *.trace.json.gz under {path}")
    return found[-1]


def load_events(path: Path) -> list[dict]:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        data = json.load(f)
    return data["traceEvents"] if isinstance(data, dict) else data


def kind_of(name: str) -> str:
    return next((k for k, rx in KINDS if rx.search(name)), "other")


def summarize(events: list[dict], *, process: str = r"/device:GPU", thread: str = r"^Stream", calls: int = 1) -> dict:
    """Kernels of the matching processes / threads: totals, per-call counts, and per name and kind (count, total
    and mean microseconds, share of the device time)."""
    procs = {
        e["pid"]: e.get("args", {}).get("name", "")
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name"
    }
    threads = {
        (e["pid"], e["tid"]): e.get("args", {}).get("name", "")
        for e in events
        if e.get("ph") == "M" and e.get("name") == "thread_name"
    }
    prx, trx = re.compile(process), re.compile(thread)

    def pick(keep):
        out = []
        for e in events:
            if e.get("ph") != "X" or not prx.search(procs.get(e.get("pid"), "")):
                continue
            if keep(threads.get((e.get("pid"), e.get("tid")), "")):
                out.append(e)
        return out

    kernels = pick(trx.search)
    if not kernels:  # a profiler that names its streams otherwise: every device thread but the HLO-level views
        kernels = pick(lambda name: not HLO_VIEWS.search(name))
    seen = sorted({threads.get((e.get("pid"), e.get("tid")), "") for e in kernels})
    if not kernels:
        raise ValueError(
            f"no complete events on a process matching {process!r} / thread matching {thread!r}; processes: "
            f"{sorted(set(procs.values()))}"
        )
    by_name: dict[str, list[float]] = collections.defaultdict(list)
    for e in kernels:
        by_name[e["name"]].append(float(e.get("dur", 0.0)))
    total = sum(sum(v) for v in by_name.values())
    start = min(float(e["ts"]) for e in kernels)
    end = max(float(e["ts"]) + float(e.get("dur", 0.0)) for e in kernels)
    rows = sorted(
        ({"name": n, "kind": kind_of(n), "count": len(v), "total_us": sum(v), "mean_us": sum(v) / len(v)}
         for n, v in by_name.items()),
        key=lambda r: -r["total_us"],
    )  # fmt: skip
    kinds: dict[str, dict] = {}
    for r in rows:
        k = kinds.setdefault(r["kind"], {"kind": r["kind"], "count": 0, "total_us": 0.0})
        k["count"] += r["count"]
        k["total_us"] += r["total_us"]
    for r in (*rows, *kinds.values()):
        r["share"] = r["total_us"] / total if total else 0.0
    return {
        "kernels": len(kernels),
        "threads": seen,
        "calls": calls,
        "kernels_per_call": len(kernels) / calls,
        "busy_us": total,
        "busy_us_per_call": total / calls,
        "span_us": end - start,
        "mean_kernel_us": total / len(kernels),
        "by_kind": sorted(kinds.values(), key=lambda r: -r["total_us"]),
        "by_name": rows,
    }


def to_markdown(s: dict, *, top: int = 15) -> str:
    c = s["calls"]
    lines = [
        f"{s['kernels']} kernels over {c} call(s): {s['kernels_per_call']:.0f} per call, device busy "
        f"{s['busy_us_per_call'] / 1e3:.3f} ms per call (mean kernel {s['mean_kernel_us']:.2f} us; span of the "
        f"trace {s['span_us'] / 1e3:.1f} ms)",
        "",
        "| kind | kernels per call | ms per call | share |",
        "|---|---:|---:|---:|",
    ]
    for r in s["by_kind"]:
        lines.append(
            f"| {r['kind']} | {r['count'] / c:.0f} | {r['total_us'] / c / 1e3:.3f} | {100 * r['share']:.1f}% |"
        )
    lines += ["", "| kernel | kind | per call | mean us | ms per call | share |", "|---|---|---:|---:|---:|---:|"]
    for r in s["by_name"][:top]:
        name = r["name"] if len(r["name"]) <= 70 else r["name"][:67] + "..."
        lines.append(
            f"| `{name}` | {r['kind']} | {r['count'] / c:.1f} | {r['mean_us']:.2f} | {r['total_us'] / c / 1e3:.3f} | "
            f"{100 * r['share']:.1f}% |"
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("trace", type=Path, help="a trace file or a directory holding one (the newest is read)")
    ap.add_argument("--calls", type=int, default=1, help="how many calls the trace holds (per-call figures)")
    ap.add_argument("--process", default=r"/device:GPU", help="regex on the process name")
    ap.add_argument("--thread", default=r"^Stream", help="regex on the thread name (a GPU's CUDA streams)")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--out", type=Path, default=None, help="also write the markdown here (and .json beside it)")
    args = ap.parse_args(argv)
    if args.calls < 1:
        ap.error("--calls must be >= 1")
    path = find_trace(args.trace)
    s = summarize(load_events(path), process=args.process, thread=args.thread, calls=args.calls)
    md = f"trace: {path}\n\n" + to_markdown(s, top=args.top)
    print(md)
    if args.out:
        args.out.write_text(md + "\n")
        args.out.with_suffix(".json").write_text(json.dumps(s, indent=1))


if __name__ == "__main__":
    sys.exit(main())
