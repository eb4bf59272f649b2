"""The issue-29 benchmark modes run on the CPU with the tiny variant and report what they promise: bench_backbone's
rtc mode (the force fast loop beside the reference, medians and p90, the header, MFU peak n/a on a CPU) and the
peak by device kind; bench_fk's end-to-end labels CLI run (every part timed); bench_serve's RTC splice measure
(issue 30: the step across each splice against the steps within a chunk)."""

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


def test_largest_batch_search_against_brute_force():
    """The auto train search (double, then bisect to --batch-step) finds the largest multiple of the step that
    fits, for every memory limit, in a logarithmic number of probes."""
    bench = _load("bench_backbone")
    for limit in range(4, 500):
        probes = []

        def run(b, limit=limit, probes=probes):
            probes.append(b)
            return None if b > limit else {"batch": b}

        fit, oom = bench.largest_batch(run, 4, 512, 4)
        brute = max(b for b in range(4, min(limit, 512) + 1, 4))
        assert fit == brute, (limit, fit, probes)
        assert oom is None if limit >= 512 else oom == fit + 4
        assert len(probes) <= 2 * 8, probes
    assert bench.largest_batch(lambda b: None, 4, 512, 4) == (None, 4)


@pytest.mark.slow
def test_bench_fk_end_to_end(tmp_path, capsys):
    bench = _load("bench_fk")
    assert bench.main(["--e2e", "--frames", "200", "--episode-len", "80", "--workdir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for part in ("parquet read", "FK + gate", "sidecar write", "MJX FK alone", "labels CLI end to end"):
        assert part in out
    assert (tmp_path / "synthetic" / "amc_labels" / "labels.npz").exists()


def test_bench_fk_dataset_dir_is_built_once_then_reused(tmp_path, capsys):
    bench = _load("bench_fk")
    ds = tmp_path / "ds"
    argv = ["--e2e", "--frames", "120", "--episode-len", "60", "--dataset-dir", str(ds)]
    assert bench.main(argv) == 0
    assert "dataset build" in capsys.readouterr().out
    info = (ds / "meta" / "info.json").stat().st_mtime_ns
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    assert "dataset reused" in out and "labels CLI end to end" in out
    assert (ds / "meta" / "info.json").stat().st_mtime_ns == info  # not rewritten
    assert bench.main([*argv[:2], "100", *argv[3:]]) == 0  # other --frames: rebuilt in place
    assert "dataset build" in capsys.readouterr().out
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("not a dataset")
    with pytest.raises(SystemExit, match="not replacing it"):
        bench.main([*argv[:-1], str(other)])
    assert (other / "keep.txt").exists()


def test_bench_serve_splice_steps():
    """The executed path of a horizon under RTC: the chunk's targets 0..9, the update's from 10 on. A path moving
    (1, 1) per step whose update at offset 10 shifts every regenerated target by 3 on one coordinate: within steps
    sqrt 2, the splice step |(4, 1)| (the committed step sqrt 2 there, the target moved 3); an update that changes an
    executed target is refused; the summary's ratio is splice / within."""
    import numpy as np

    bench = _load("bench_serve")
    h = 50
    base = np.arange(h, dtype=np.float64)[:, None] * np.ones((1, 2))  # (H, S = 2): one point per target
    new = base.copy()
    new[10:, 0] += 3.0  # the regenerated suffix moved by 3 on the first coordinate
    ident = lambda a: np.asarray(a, np.float64)[:, None, :]  # noqa: E731  (joint space: one point)
    steps = bench.splice_steps([(0, base), (10, new)], ident)
    assert steps["within"].size == 9 + 39 and np.allclose(steps["within"], np.sqrt(2))
    np.testing.assert_allclose(steps["splice"], [np.hypot(4.0, 1.0)])
    np.testing.assert_allclose(steps["committed"], [np.sqrt(2)])
    np.testing.assert_allclose(steps["moved"], [3.0])
    bad = new.copy()
    bad[9] += 1.0
    with pytest.raises(ValueError, match="changed executed targets"):
        bench.splice_steps([(0, base), (10, bad)], ident)
    summary = bench.splice_summary([[(0, base), (10, new)]] * 2, ident, "rad (joint space)")
    assert summary["n_splice"] == 2 and summary["splice_over_within"] == pytest.approx(np.hypot(4, 1) / np.sqrt(2))
    assert list(summary["splice_over_within_by_offset"]) == [10]


@pytest.mark.slow
def test_bench_serve_reports_the_splice_on_tiny(tmp_path, capsys):
    """End to end on a random tiny checkpoint served by a child process: latency rows and the splice line, the
    built-in robot's TCP steps in mm."""
    bench = _load("bench_serve")
    out = tmp_path / "serve.json"
    bench.main(["--variant", "tiny", "--calls", "2", "--warmup", "1", "--camera-size", "32", "--set", "num_steps=2",
                "--set", "xla_opt_level=0", "--out", str(out)])  # fmt: skip
    rep = json.loads(out.read_text())
    sp = rep["splice"]
    assert sp["unit"] == "mm (TCP)" and sp["n_splice"] == 2 * 2 * 4 and sp["n_within"] == 2 * 2 * 45
    assert all(v >= 0 for v in sp["median"].values()) and set(sp["splice_over_within_by_offset"]) == {
        "10", "20", "30", "40"}  # fmt: skip
    assert "RTC splice, mm (TCP) per step" in capsys.readouterr().out
