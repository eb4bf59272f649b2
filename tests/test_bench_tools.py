"""The issue-29 benchmark modes run on the CPU with the tiny variant and report what they promise: bench_backbone's
rtc mode (the force fast loop beside the reference, medians and p90, the header, MFU peak n/a on a CPU) and the
peak by device kind; bench_fk's end-to-end labels CLI run (every part timed)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from amc_jax.typing import unchecked

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_bench_backbone_rtc_mode_on_tiny(tmp_path, capsys):
    bench = _load("bench_backbone")
    out = tmp_path / "fast.json"
    # checks off: `jit(...).lower(...).compile()` rebuilds the Observation from abstract ArgInfo leaves
    with unchecked():
        bench.main(["--variant", "tiny", "--mode", "rtc", "--runs", "2", "--warmup", "1", "--num-steps", "2",
                    "--dtype", "float32", "--out", str(out)])  # fmt: skip
    rep = json.loads(out.read_text())
    assert rep["command"].startswith("python tools/bench_backbone.py --variant tiny") and rep["jax"] and rep["date"]
    (rtc,) = rep["results"]  # the chunk mode's cases are the same machinery (and the eval tests' fast path)
    assert rtc["mode"] == "rtc"
    for k in ("one_call", "force_correct", "suffix_denoise", "reference_2_calls"):
        assert rtc[k]["n"] == 2 and 0 < rtc[k]["median_ms"] <= rtc[k]["p90_ms"] + 1e-9
    assert "peak n/a" in capsys.readouterr().out


def test_device_peak_by_kind():
    bench = _load("bench_backbone")

    class Dev:
        def __init__(self, platform, kind):
            self.platform, self.device_kind = platform, kind

    assert bench.device_peak(Dev("gpu", "NVIDIA H100 80GB HBM3")) == 989e12
    assert bench.device_peak(Dev("gpu", "NVIDIA H200")) == 989e12
    assert bench.device_peak(Dev("cpu", "cpu")) is None


@pytest.mark.slow
def test_bench_fk_end_to_end(tmp_path, capsys):
    bench = _load("bench_fk")
    assert bench.main(["--e2e", "--frames", "200", "--episode-len", "80", "--workdir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for part in ("parquet read", "FK + gate", "sidecar write", "MJX FK alone", "labels CLI end to end"):
        assert part in out
    assert (tmp_path / "synthetic" / "amc_labels" / "labels.npz").exists()
