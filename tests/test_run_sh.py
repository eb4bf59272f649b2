"""experiments/sim_small/run.sh as a chain of calls (issue 28, item 2); every phase is faked (experiments_fake_python).

- A call under a small BUDGET stops before a phase that does not fit, or cuts a training phase at its limit (the
  trainer saves and exits 75); the next call skips the phases with a done-marker and resumes the cut one; the chain
  ends with exit 0, every phase having run to completion exactly once, and results.tgz packed after every call.
- SIGTERM to the script, or to its whole process group, mid-training: the trainer gets one SIGTERM, saves and exits
  75; its compiler subprocess is never signalled; the script exits 143, and a later call resumes from the saved step.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FAKE = Path(__file__).with_name("experiments_fake_python.py")


@pytest.fixture
def env(tmp_path) -> dict:
    py = tmp_path / "python"
    py.write_text(f'#!/bin/sh\nexec {sys.executable} {FAKE} "$@"\n')
    py.chmod(0o755)
    return {**os.environ, "PYTHON": str(py), "FAKE_LOG": str(tmp_path / "calls.log"), "WORKDIR": str(tmp_path / "w"),
            "OUT": str(tmp_path / "out"), "PIPELINE": "amc", "VARIANT": "tiny", "STEPS": "40", "MARGIN": "0",
            "MIN_TRAIN": "1", "GRACE": "10", "LIMIT_TRAIN": "100", "LIMIT_EVAL": "1", "LIMIT_CL": "1", "LIMIT_GEN": "1",
            "LIMIT_LABELS": "1", "LIMIT_NORM": "1"}  # fmt: skip


def _call(env: dict, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "experiments/sim_small/run.sh"], cwd=REPO, env={**env, **kw}, capture_output=True,
                          text=True, timeout=120)  # fmt: skip


def _calls(env: dict) -> list[str]:
    return Path(env["FAKE_LOG"]).read_text().splitlines()


@pytest.mark.slow
def test_a_chain_of_short_calls_finishes_every_phase_once(env):
    rcs = []
    for _ in range(12):
        r = _call(env, BUDGET="4")  # 40 fake steps of 0.05 s per stage: each call stops in or before a stage
        rcs.append(r.returncode)
        assert (Path(env["OUT"]) / "results.tgz").is_file()
        if r.returncode != 75:
            break
    assert rcs[-1] == 0 and len(rcs) > 2 and set(rcs[:-1]) == {75}, rcs
    calls = _calls(env)
    assert sum("amc_jax.sim.generate" in c for c in calls) == 1
    for stage in ("zt", "zm", "b1", "b2"):
        assert f"train {stage} done 40" in calls
        assert sum(c.startswith(f"train {stage} from 0") for c in calls) == 1  # later starts resume
    evals = [c for c in calls if "amc_jax.eval" in c]
    assert len(evals) == len(set(evals)) == 8  # each evaluation once, none repeated after it succeeded
    log = (Path(env["WORKDIR"]) / "results" / "run.log").read_text()
    assert "skip generate: done in an earlier call" in log
    assert "a rerun resumes it" in log or "rerun to continue" in log  # cut at its limit, or stopped before a phase
    assert _call(env, BUDGET="4").returncode == 0  # all done: the next call only skips


@pytest.mark.slow
def test_action_mode_reaches_the_norm_stats_and_every_training_run(env):
    r = _call(env, ACTION_MODE="absolute", STEPS="2", BUDGET="100")
    assert r.returncode == 0, r.stdout + r.stderr
    calls = _calls(env)
    norm = [c for c in calls if "compute_norm_stats.py" in c]
    assert len(norm) == 1 and norm[0].endswith("--action-mode absolute"), norm
    for stage in ("zt", "zm", "b1", "b2"):
        assert f"train {stage} action_mode absolute" in calls, calls


@pytest.mark.slow
@pytest.mark.parametrize("target", ["script", "group"])
def test_sigterm_mid_training_saves_and_spares_the_compiler(env, target):
    env = {**env, "FAKE_COMPILE_S": "1.5", "FAKE_STEP_S": "0.2"}
    p = subprocess.Popen(["bash", "experiments/sim_small/run.sh"], cwd=REPO, env=env, start_new_session=True,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    started = Path(env["WORKDIR"]) / "zt" / "started"
    deadline = time.time() + 60
    while not started.is_file() and time.time() < deadline:
        time.sleep(0.05)
    assert started.is_file(), "the fake z_T never started"
    time.sleep(0.3)  # inside the fake compile
    if target == "script":
        p.send_signal(signal.SIGTERM)
    else:  # what a machine's limit may do: the whole process group of the command
        os.killpg(p.pid, signal.SIGTERM)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 143, out
    assert not (Path(env["WORKDIR"]) / "zt" / "compiler_got_TERM").exists()
    calls = _calls(env)
    assert any(c.startswith("train zt interrupted at") for c in calls), calls
    assert (Path(env["OUT"]) / "results.tgz").is_file()
    saved = int((Path(env["WORKDIR"]) / "zt" / "checkpoints" / "step").read_text())
    r = _call(env, BUDGET="3")
    assert f"train zt from {saved}" in _calls(env) and r.returncode in (0, 75)
