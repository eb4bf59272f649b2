"""Multi-host code paths on CPU: 2 `jax.distributed` processes over loopback (gloo) vs a single-process reference.

Runs `tools/multihost_cpu.py` (see its docstring) with one CPU device per process and fsdp=2, so the fsdp axis of
the ('data', 'fsdp') mesh spans the two processes: every FSDP-sharded parameter has one half in each process, each
process feeds only its own half of the global batch, and the checkpoint is written jointly. Asserts on the JSON each
process writes. The launcher kills its children after a timeout, and subprocess.run bounds the launcher, so the
test cannot hang.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[2] / "tools" / "multihost_cpu.py"
N = 2
STEPS = 2
# Per phase (workers, then reference). CI runs this beside another xdist worker on 2 cores, where the two processes
# compile slowly: the module took 233 s here beside one other pytest run, and a 240 s limit timed out in CI on d178adc.
PHASE_TIMEOUT = 600


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("multihost")
    cmd = [
        sys.executable, str(TOOL), "--num-processes", str(N), "--devices-per-process", "1", "--fsdp", "2",
        "--steps", str(STEPS), "--batch", "4", "--out", str(out), "--timeout", str(PHASE_TIMEOUT),
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=2 * PHASE_TIMEOUT + 60)
    summary_file = out / "summary.json"
    assert summary_file.is_file(), f"launcher wrote no summary (rc {proc.returncode}):\n{proc.stderr[-3000:]}"
    summary = json.loads(summary_file.read_text())
    res = [json.loads((out / f"result_{i}.json").read_text()) if (out / f"result_{i}.json").is_file() else None
           for i in range(N)]  # fmt: skip
    ref_file = out / "result_ref.json"
    ref = json.loads(ref_file.read_text()) if ref_file.is_file() else None
    errors = " | ".join(r.get("error", "") for r in res if r is not None and not r["ok"])
    if "gloo" in errors.lower() or "collectives" in errors.lower():
        pytest.skip(f"gloo CPU collectives unavailable in this jax: {errors}")
    logs = {p.name: p.read_text()[-2000:] for p in out.glob("log_*.txt")}
    assert summary["multi_trouble"] is None, f"{summary['multi_trouble']}: {errors}\n{logs}"
    assert summary.get("ref_trouble") is None, f"reference: {summary.get('ref_trouble')}\n{logs.get('log_ref.txt')}"
    return summary, res, ref


@pytest.mark.slow
def test_processes_see_the_global_mesh(run):
    _, res, _ = run
    assert sorted(r["process_index"] for r in res) == list(range(N))
    for r in res:
        assert r["process_count"] == N and r["local_device_count"] == 1 and r["device_count"] == N
        assert r["collectives"] == "gloo"
        assert r["mesh_shape"] == {"data": 1, "fsdp": 2}
        # The fsdp axis crosses the process boundary, so sharded leaves really are split between processes.
        assert r["processes_per_fsdp_group"] == [2]
        assert 0 < r["fsdp_sharded_leaves"] <= r["param_leaves"]


@pytest.mark.slow
def test_process_local_data_is_disjoint_and_lands_in_its_rows(run):
    _, res, _ = run
    per_host = 4 // N
    rows = [r["rows"] for r in res]
    for i, r in enumerate(res):
        assert all(rw == rows[i][0] and len(rw) == per_host for rw in r["rows"])  # the same rows every step
        assert all(r["local_rows_match"])  # the global array's local rows are exactly the local batch
    assert sorted(x for rw in rows for x in rw[0]) == list(range(4))
    frames = [set(sum(r["frame_index"], [])) for r in res]
    assert all(len(f) == STEPS * per_host for f in frames)
    assert not frames[0] & frames[1]
    # Fake-source sharding is [shard_index::shard_count]: every sample of process i is i mod N.
    for i, f in enumerate(frames):
        assert {x % N for x in f} == {res[i]["process_index"]}


@pytest.mark.slow
def test_loss_matches_single_process_reference(run):
    _, res, ref = run
    assert ref is not None and ref["ok"], ref and ref.get("error")
    assert ref["process_count"] == 1 and ref["device_count"] == N
    # The reference's global batch is the processes' shards in row order.
    order = sorted(res, key=lambda r: r["rows"][0][0])
    for s in range(STEPS):
        assert [x for r in order for x in r["frame_index"][s]] == ref["frame_index"][s]
    assert res[0]["losses"] == res[1]["losses"]  # one replicated scalar
    assert len(ref["losses"]) == STEPS
    for a, b in zip(res[0]["losses"], ref["losses"]):
        assert a == pytest.approx(b, rel=1e-4)
    assert res[0]["losses"][0] != res[0]["losses"][1]  # the steps did something (different batches, updated params)
    for key in ("sum", "sumsq"):
        assert res[0]["params"][key] == pytest.approx(ref["params"][key], rel=1e-4)


@pytest.mark.slow
def test_checkpoint_saved_by_all_and_restored_exactly(run):
    _, res, _ = run
    for r in res:
        c = r["checkpoint"]
        assert c["saved"] and c["checkpoint_steps"] == [STEPS] and c["restored_step"] == STEPS
        assert {"params", "train_state", "data", "assets"} <= set(c["checkpoint_items"])
        assert c["params_equal"], c["params_mismatched"]
        assert c["shardings_equal"], c["shardings_mismatched"]
        assert c["opt_state_equal"]
        assert c["restored_params"] == r["params"]
        assert c["restored_assets"] == {"who": "multihost_cpu", "steps": STEPS}
        assert c["data_resume_ok"]  # each process's grain iterator resumes at its own next batch
    assert not set(res[0]["checkpoint"]["next_frame_index"]) & set(res[1]["checkpoint"]["next_frame_index"])


@pytest.mark.slow
def test_launcher_summary_agrees(run):
    summary, _, _ = run
    assert summary["ok"], summary["failures"]


# ----------------------------------------------------------------------------- the launcher's own guarantees
def _tool():
    import importlib.util

    spec = importlib.util.spec_from_file_location("multihost_cpu", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fake_results(tmp_path, **change):
    """Result JSONs as a passing 2-process run writes them; `change` patches worker 1 / the reference."""
    ck = {k: True for k in ("saved", "params_equal", "shardings_equal", "opt_state_equal", "data_resume_ok")}
    base = {"ok": True, "losses": [3.0, 2.9], "local_rows_match": [True, True], "checkpoint": ck}
    w0 = {**base, "process_id": 0, "process_index": 0, "rows": [[0, 1]], "frame_index": [[0, 2], [4, 6]]}
    w1 = {**base, "process_id": 1, "process_index": 1, "rows": [[2, 3]], "frame_index": [[1, 3], [5, 7]]}
    ref = {"ok": True, "losses": [3.0, 2.9], "frame_index": [[0, 2, 1, 3], [4, 6, 5, 7]]}
    w1.update(change.get("w1", {}))
    ref.update(change.get("ref", {}))
    for name, r in (("result_0", w0), ("result_1", w1), ("result_ref", ref)):
        (tmp_path / f"{name}.json").write_text(json.dumps(r))
    return _tool().check(tmp_path, 2)


def test_check_accepts_a_consistent_run(tmp_path):
    assert _fake_results(tmp_path) == {"ok": True, "failures": []}


@pytest.mark.parametrize(
    "change, expect",
    [
        ({"w1": {"frame_index": [[0, 3], [5, 7]]}}, "overlapping samples"),
        ({"w1": {"losses": [3.0, 2.8]}}, "disagree on the loss"),
        ({"ref": {"losses": [3.0, 2.8]}}, "!= single-process"),
        ({"ref": {"frame_index": [[1, 3, 0, 2], [4, 6, 5, 7]]}}, "not the processes' shards"),
        ({"w1": {"local_rows_match": [True, False]}}, "differ from its local batch"),
        ({"w1": {"checkpoint": {"params_equal": False}}}, "params_equal is false"),
        ({"w1": {"ok": False, "error": "RuntimeError: boom"}}, "worker 1: RuntimeError: boom"),
        ({"ref": {"ok": False, "error": "OOM"}}, "reference failed: OOM"),
    ],
)
def test_check_names_each_failure(tmp_path, change, expect):
    out = _fake_results(tmp_path, **change)
    assert not out["ok"]
    assert any(expect in f for f in out["failures"]), out["failures"]


def test_launcher_kills_its_children_on_timeout(tmp_path):
    """A 3 s budget per phase cannot even import jax in the workers: they are killed, nothing hangs."""
    cmd = [sys.executable, str(TOOL), "--num-processes", "2", "--out", str(tmp_path), "--timeout", "3"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["multi_trouble"] == "timeout" and summary["ref_trouble"] == "timeout"
    assert summary["total_seconds"] < 30
    assert not summary["ok"] and any("missing worker results" in f for f in summary["failures"])


def test_bad_arguments_are_named():
    for argv, expect in (
        (["--fsdp", "3"], "does not divide the 4 global devices"),
        (["--batch", "6"], "not divisible by the 4 global devices"),
    ):
        proc = subprocess.run([sys.executable, str(TOOL), *argv], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and expect in proc.stderr, proc.stderr
