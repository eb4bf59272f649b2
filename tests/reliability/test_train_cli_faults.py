"""`python -m amc_jax.train` itself under SIGTERM (tiny B1 on fake data, the issue's setting): the step in progress
is saved, the process exits 75 with one line, and its progress and start-up messages were on stderr all along.

Resuming to bitwise-equal parameters after SIGTERM / SIGINT is pinned on the quicker toy run
(test_process_faults.py); both go through the same loop and checkpointer.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from .conftest import REPO


@pytest.mark.slow
def test_sigterm_saves_the_current_step_and_exits_75(tmp_path, sub_env):
    wd = tmp_path / "b1"
    cmd = [sys.executable, "-m", "amc_jax.train", "--config", "configs/b1.py:tiny", "--workdir", str(wd),
           "--set", "progress=false", "--set", "tensorboard=false", "--set", "log_interval=1"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, env=sub_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = wd / "metrics.jsonl"
    t0 = time.time()
    while not (metrics.is_file() and metrics.read_text().count("\n") >= 2):
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() - t0 < 400
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 75, err[-3000:]
    assert "Traceback" not in err
    line = next(ln for ln in err.splitlines() if "interrupted by SIGTERM" in ln)
    step = int(line.split(" at step ")[1].split(";")[0])
    assert line == (f"python -m amc_jax.train: interrupted by SIGTERM at step {step}; saved step {step} in "
                    f"{wd / 'checkpoints'}; rerun the same command to resume")  # fmt: skip
    assert 2 <= step < 60  # b1 tiny saves every 30 steps: this one was saved because of the signal
    assert sorted(p.name for p in (wd / "checkpoints").iterdir()) == [str(step)]
    assert "INFO amc_jax.train: stage b1, route amc, model tiny" in err  # info messages reach the screen
    assert "b1 step 1/60: loss" in err  # a progress line per logged step without the bar
