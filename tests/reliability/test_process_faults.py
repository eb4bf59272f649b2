"""Real training processes stopped from outside: SIGTERM and SIGINT (saved, exit 75, resumed to the same state), ten
SIGKILLs during checkpoint saves (always resumable, bitwise-equal end state) and a full disk (one line, resumable).

The processes run `tests/reliability/_toy_train.py`: the project's loop, checkpointer (async orbax saves), grain
data iterator, AdamW and CLI plumbing around a one-layer force predictor, so each one starts in seconds. The CLI of
`python -m amc_jax.train` itself is interrupted in test_train_cli_faults.py.
"""

from __future__ import annotations

import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from .conftest import TOY
from .conftest import error_line
from .conftest import run_py

pytestmark = pytest.mark.slow

STEPS = 400  # long enough that a signal sent 0.2 s after one more logged record lands before the end (60 did not on
# an idle machine once the toy's step compiled once for the whole run)


def committed(workdir: Path) -> list[int]:
    d = workdir / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def in_flight(workdir: Path) -> list[int]:
    d = workdir / "checkpoints"
    return sorted(int(p.name.split(".")[0]) for p in d.glob("*.orbax-checkpoint-tmp*")) if d.is_dir() else []


def same_npz(a: Path, b: Path) -> None:
    x, y = np.load(a), np.load(b)
    assert sorted(x.files) == sorted(y.files)
    for k in x.files:
        assert x[k].dtype == y[k].dtype and x[k].tobytes() == y[k].tobytes(), k


def toy(workdir: Path, *extra) -> list[str]:
    return [sys.executable, str(TOY), "--workdir", str(workdir), "--steps", str(STEPS), *map(str, extra)]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, sub_env) -> Path:
    """The uninterrupted run's final parameters, optimizer state and data position."""
    wd = tmp_path_factory.mktemp("toy_ref")
    r = run_py([TOY, "--workdir", wd, "--steps", STEPS, "--save-interval", 1000], sub_env)
    assert r.returncode == 0, r.stderr[-3000:]
    return wd / "final.npz"


def _wait_for(pred, proc: subprocess.Popen, timeout: float = 240.0) -> None:
    t0 = time.time()
    while not pred():
        assert proc.poll() is None, f"the run ended (rc {proc.returncode}) before it could be interrupted"
        assert time.time() - t0 < timeout, "timed out waiting for the run to make progress"
        time.sleep(0.01)


def _interrupt(wd: Path, sig: signal.Signals, env: dict, after_records: int) -> int:
    """Start the run in `wd`, send `sig` once it has logged `after_records` more records; returns the saved step."""
    metrics = wd / "metrics.jsonl"
    n0 = metrics.read_text().count("\n") if metrics.is_file() else 0
    # no periodic save before the end: the step at the signal is saved only because of the signal
    proc = subprocess.Popen(toy(wd, "--save-interval", 1000), env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    _wait_for(lambda: metrics.is_file() and metrics.read_text().count("\n") >= n0 + after_records, proc)
    time.sleep(0.2)
    t0 = time.time()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 75, err[-3000:]
    assert "Traceback" not in err and time.time() - t0 < 60
    line = next(ln for ln in err.splitlines() if "interrupted by" in ln)
    step = int(line.split(" at step ")[1].split(";")[0])
    assert line == (f"_toy_train.py: interrupted by {sig.name} at step {step}; saved step {step} in "
                    f"{wd / 'checkpoints'}; rerun the same command to resume")  # fmt: skip
    assert committed(wd)[-1] == step and not in_flight(wd)
    return step


def test_sigterm_then_sigint_save_the_current_step_and_resume_to_the_same_state(tmp_path, sub_env, reference):
    """SIGTERM mid-run, the same command again, SIGINT (Ctrl-C) mid-run, the same command to the end: each signal
    saves the step it interrupts, and the end state is bitwise the uninterrupted run's."""
    wd = tmp_path / "wd"
    first = _interrupt(wd, signal.SIGTERM, sub_env, after_records=1)
    assert committed(wd) == [first] and 4 <= first < STEPS
    second = _interrupt(wd, signal.SIGINT, sub_env, after_records=1)
    assert committed(wd) == [first, second] and first < second < STEPS
    r = run_py(toy(wd, "--save-interval", 1000)[1:], sub_env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"resumed from {second}" in r.stdout
    assert f"from step {second} of {STEPS}" in r.stderr  # the resume message is visible by default
    same_npz(wd / "final.npz", reference)


@pytest.mark.long  # about 110 s of ten killed processes: CI's second stage
def test_ten_kills_during_saves_always_resume_to_the_same_state(tmp_path, sub_env, reference):
    """SIGKILL while orbax writes a step (its temporary directory exists): the run restarts from the newest
    committed step every time, never from a half-written one, and ends bitwise equal to the uninterrupted run."""
    wd = tmp_path / "wd"
    rng = random.Random(0)
    kills, last = 0, -1
    while kills < 10:
        before = committed(wd)
        ahead = rng.randint(0, 2)  # kill during the save of a step this far past the newest committed one
        target = (before[-1] if before else 0) + 1 + ahead
        proc = subprocess.Popen(toy(wd), env=sub_env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        _wait_for(lambda t=target: any(s >= t for s in in_flight(wd)), proc)
        time.sleep(rng.uniform(0.0, 0.02))
        proc.kill()
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == -signal.SIGKILL, err[-3000:]  # it was running, not failing to resume
        kills += 1
        now = committed(wd)
        assert now and now[-1] >= max(last, before[-1] if before else -1)  # progress is never lost
        last = now[-1]
        assert last < STEPS - 3, "too few steps left to kill the run during a save"
    r = run_py(toy(wd)[1:], sub_env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"resumed from {last}" in r.stdout
    same_npz(wd / "final.npz", reference)


def _can_mount_tmpfs() -> str | None:
    """None if `unshare -rm` can mount a tmpfs here (as root, or with user namespaces), else why not."""
    if sys.platform != "linux" or shutil.which("unshare") is None:
        return "needs Linux with util-linux unshare"
    r = subprocess.run(["unshare", "-rm", "sh", "-c", "d=$(mktemp -d) && mount -t tmpfs -o size=64k tmpfs $d"],
                       capture_output=True, text=True)  # fmt: skip
    return None if r.returncode == 0 else f"cannot mount a tmpfs in a user namespace: {r.stderr.strip()[:200]}"


def test_full_disk_is_one_line_and_the_run_resumes_once_space_is_back(tmp_path, sub_env):
    why = _can_mount_tmpfs()
    if why is not None:
        pytest.skip(why)
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    # one checkpoint of the 128-row ballast is ~0.5 MB: the second commit does not fit in 1.2 MB
    cmd = f"{sys.executable} {TOY} --workdir {mnt}/wd --steps 8 --width 128 --save-interval 1"
    script = (f"mount -t tmpfs -o size=1200k tmpfs {mnt} || exit 97; {cmd} >{tmp_path}/out1 2>{tmp_path}/err1; "
              f"echo $? >{tmp_path}/rc1; ls {mnt}/wd/checkpoints >{tmp_path}/ls1; mount -o remount,size=32m {mnt}; "
              f"{cmd} >{tmp_path}/out2 2>{tmp_path}/err2; echo $? >{tmp_path}/rc2")  # fmt: skip
    r = subprocess.run(["unshare", "-rm", "sh", "-c", script], env=sub_env, capture_output=True, text=True,
                       timeout=300)  # fmt: skip
    assert r.returncode != 97, r.stderr
    err1 = (tmp_path / "err1").read_text()
    assert (tmp_path / "rc1").read_text().strip() == "1", err1[-3000:]
    line = error_line(err1)
    assert "no space left on device" in line and f"{mnt}/wd/checkpoints" in line, line
    # issue 31.6: nothing but that line: no absl / orbax ERROR records, no traceback (--debug shows them)
    assert not [ln for ln in err1.splitlines() if " ERROR " in ln], err1[-3000:]
    assert "Traceback" not in err1, err1[-3000:]
    steps = sorted(int(s) for s in (tmp_path / "ls1").read_text().split() if s.isdigit())
    assert steps, "no step was committed before the disk filled up"
    err2 = (tmp_path / "err2").read_text()
    assert (tmp_path / "rc2").read_text().strip() == "0", err2[-3000:]
    assert f"resumed from {steps[-1]}" in (tmp_path / "out2").read_text()
