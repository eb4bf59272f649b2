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
