"""tools/trace_summary.py on a hand-built perfetto / Chrome trace: the stream kernels of the device process are
counted once (not again under the XLA Ops view), per call, by name and by kind, with shares that sum to one; a
trace whose streams are named otherwise falls back to every non-HLO thread; a trace without a device process is a
clear error; the newest trace under a directory is the one read."""

from __future__ import annotations

import gzip
import importlib.util
import json
import os
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _load():
    spec = importlib.util.spec_from_file_location("trace_summary", TOOLS / "trace_summary.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _meta(kind, pid, name, tid=None):
    e = {"ph": "M", "name": kind, "pid": pid, "args": {"name": name}}
    if tid is not None:
        e["tid"] = tid
    return e


def _x(pid, tid, name, ts, dur):
    return {"ph": "X", "pid": pid, "tid": tid, "name": name, "ts": ts, "dur": dur}


def _trace(stream_name="Stream #13(Compute)"):
    ev = [
        _meta("process_name", 1, "/device:GPU:0 (NVIDIA H100)"),
        _meta("thread_name", 1, stream_name, 7),
        _meta("thread_name", 1, "XLA Ops", 8),
        _meta("process_name", 2, "/host:CPU"),
        _meta("thread_name", 2, "python", 3),
    ]
    t = 0.0
    for _call in range(2):  # two calls: 3 gemms of 10 us, 4 fusions of 2.5 us, 1 cuDNN attention of 20 us each
        for name, dur, n in (
            ("sm90_xmma_gemm_bf16", 10.0, 3),
            ("loop_add_fusion", 2.5, 4),
            ("cudnn_fmha_fwd", 20.0, 1),
        ):
            for _ in range(n):
                ev.append(_x(1, 7, name, t, dur))
                ev.append(_x(1, 8, "fusion.3", t, dur))  # the HLO view of the same time: not counted
                t += dur + 1.0
    ev.append(_x(2, 3, "PjitFunction(chunk)", 0.0, t))  # host time: not a kernel
    return ev


def test_counts_kernels_once_per_call_by_kind(tmp_path):
    ts = _load()
    s = ts.summarize(_trace(), calls=2)
    assert s["kernels"] == 16 and s["kernels_per_call"] == 8
    assert s["busy_us_per_call"] == pytest.approx(3 * 10 + 4 * 2.5 + 20)
    kinds = {r["kind"]: r for r in s["by_kind"]}
    assert kinds["matmul (cuBLAS / CUTLASS / Triton gemm)"]["total_us"] == pytest.approx(60.0)
    assert kinds["attention (cuDNN / fmha)"]["count"] == 2
    assert sum(r["share"] for r in s["by_kind"]) == pytest.approx(1.0)
    assert s["by_name"][0]["name"] == "sm90_xmma_gemm_bf16" and s["by_name"][0]["mean_us"] == pytest.approx(10.0)
    md = ts.to_markdown(s, top=2)
    assert "8 per call" in md and "cudnn_fmha_fwd" in md and md.count("\n| `") == 2


def test_fallback_threads_and_errors(tmp_path):
    ts = _load()
    s = ts.summarize(_trace(stream_name="GPU stream 0"), calls=1)  # no "Stream #" thread: every non-HLO thread
    assert s["kernels"] == 16 and s["threads"] == ["GPU stream 0"]
    with pytest.raises(ValueError, match="processes"):
        ts.summarize(_trace(), process=r"/device:TPU")


def test_reads_the_newest_trace_under_a_directory(tmp_path, capsys):
    ts = _load()
    old, new = tmp_path / "a" / "perfetto_trace.json.gz", tmp_path / "b" / "perfetto_trace.json.gz"
    for p, ev in ((old, _trace()[:5]), (new, _trace())):
        p.parent.mkdir()
        with gzip.open(p, "wt") as f:
            json.dump({"traceEvents": ev}, f)
    os.utime(old, (1, 1))
    assert ts.find_trace(tmp_path) == new
    ts.main([str(tmp_path), "--calls", "2", "--out", str(tmp_path / "s.md")])
    assert "8 per call" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["kernels"] == 16
    with pytest.raises(FileNotFoundError):
        ts.find_trace(tmp_path / "a" / "missing")
