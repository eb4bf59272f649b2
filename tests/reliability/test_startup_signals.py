"""SIGTERM / SIGINT before the training loop (imports, data open, model build, restore) end `python -m amc_jax.train`
within seconds with rc 75 and one line saying nothing was saved (issue 31.4), instead of rc 143 and no word."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from .conftest import REPO


@pytest.mark.parametrize(("sig", "after_s"), [(signal.SIGTERM, 0.3), (signal.SIGTERM, 4.0), (signal.SIGINT, 2.0)])
def test_a_signal_during_start_up_exits_75_saying_nothing_was_saved(tmp_path, sub_env, sig, after_s):
    wd = tmp_path / "b1"
    cmd = [sys.executable, "-m", "amc_jax.train", "--config", "configs/b1.py:tiny", "--workdir", str(wd),
           "--set", "progress=false", "--set", "tensorboard=false"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, env=sub_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    time.sleep(after_s)
    assert proc.poll() is None
    t0 = time.time()
    os.killpg(proc.pid, sig)  # the whole group, as a scheduler sends it
    _, err = proc.communicate(timeout=30)
    assert time.time() - t0 < 10
    assert proc.returncode == 75, err[-3000:]
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "interrupted by" in ln]
    assert lines == [
        f"python -m amc_jax.train: interrupted by {sig.name} during start-up, before the training loop: nothing "
        "was saved; rerun the same command"
    ], err[-3000:]
    assert not (wd / "checkpoints").is_dir() or not any((wd / "checkpoints").iterdir())


def _wait_for_file(path, proc, timeout=300.0):
    t0 = time.time()
    while not path.is_file():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() - t0 < timeout
        time.sleep(0.02)


def _group_signal_exits_75(proc, sig, when):
    t0 = time.time()
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=30)
    assert time.time() - t0 < 10, err[-3000:]
    assert proc.returncode == 75, err[-3000:]
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "interrupted by" in ln]
    assert len(lines) == 1 and f"interrupted by {sig.name} " in lines[0], err[-3000:]
    assert lines[0].endswith("nothing was saved; rerun the same command") and any(w in lines[0] for w in when)
    return lines[0]


def test_the_toy_run_signalled_while_it_starts_exits_75(tmp_path, sub_env):
    from .conftest import TOY

    wd = tmp_path / "toy"
    cmd = [sys.executable, str(TOY), "--workdir", str(wd), "--steps", "50"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=sub_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    _wait_for_file(wd / ".amc_lock", proc)  # past the imports: building the state, compiling, or the first step
    _group_signal_exits_75(proc, signal.SIGTERM, ("during start-up", "before the first training step"))
    assert not (wd / "checkpoints").is_dir() or not any(p.name.isdigit() for p in (wd / "checkpoints").iterdir())


@pytest.mark.slow
def test_a_signal_during_the_first_compile_exits_within_seconds(tmp_path, sub_env):
    """The issue's case: the first step's compile (minutes at paper scale) used to run to its end, and one step."""
    wd = tmp_path / "b1"
    cmd = [sys.executable, "-m", "amc_jax.train", "--config", "configs/b1.py:tiny", "--workdir", str(wd),
           "--set", "progress=false", "--set", "tensorboard=false"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, env=sub_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    _wait_for_file(wd / "metrics.jsonl", proc)  # the loop's logger is open: the first step compiles now
    time.sleep(1.0)
    line = _group_signal_exits_75(proc, signal.SIGTERM, ("before the first training step",))
    assert line.startswith("python -m amc_jax.train: interrupted by SIGTERM before the first training step")
    assert not (wd / "metrics.jsonl").read_text().strip()  # no step had run


@pytest.mark.parametrize("when", ["start-up", "after the first step"])
def test_a_group_signal_with_data_workers_does_not_hang(tmp_path, sub_env, when):
    """Issue 31.5: with `data.num_workers > 0` a group SIGTERM hung runs in grain's prefetch queue (the workers got
    it too). At start-up the handler leaves by `os._exit` (nothing to join); after the first step the loop saves the
    current step from batches already prefetched and exits 75 (the workers are not joined either)."""
    from .conftest import TOY

    wd = tmp_path / "toy"
    cmd = [sys.executable, str(TOY), "--workdir", str(wd), "--steps", "100000", "--save-interval", "1000",
           "--num-workers", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, env=sub_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    if when == "start-up":
        _wait_for_file(wd / ".amc_lock", proc)
        _group_signal_exits_75(proc, signal.SIGTERM, ("during start-up", "before the first training step"))
        return
    metrics = wd / "metrics.jsonl"
    _wait_for_file(metrics, proc)
    t0 = time.time()
    while not metrics.read_text().strip():  # a step was logged: the loop's handler saves from here
        assert proc.poll() is None and time.time() - t0 < 300, proc.communicate()[1][-3000:]
        time.sleep(0.02)
    t0 = time.time()
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert time.time() - t0 < 10, err[-3000:]
    assert proc.returncode == 75, err[-3000:]
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "interrupted by" in ln]
    assert len(lines) == 1 and "interrupted by SIGTERM at step" in lines[0] and "; saved step" in lines[0], err
