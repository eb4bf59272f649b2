"""One process per workdir (issue 31.3): a second run on a live workdir is refused at once naming the holder; the lock
of a dead process is taken over with a warning; a clean exit (or SIGTERM, rc 75) releases it."""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from amc_jax.training.workdir_lock import LOCK_FILE
from amc_jax.training.workdir_lock import WorkdirLockedError
from amc_jax.training.workdir_lock import workdir_lock

from .conftest import REPO
from .conftest import TOY
from .conftest import error_line
from .conftest import run_py


def test_a_second_holder_is_refused_naming_the_first(tmp_path):
    with workdir_lock(tmp_path / "w") as path:
        holder = json.loads(path.read_text())
        assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
        with pytest.raises(WorkdirLockedError) as e:
            with workdir_lock(tmp_path / "w"):
                pass
        msg = str(e.value)
        assert f"pid {os.getpid()} on host {socket.gethostname()} (started {holder['started']})" in msg
    assert (tmp_path / "w" / LOCK_FILE).read_text() == ""  # released cleanly: names no holder
    with workdir_lock(tmp_path / "w"):  # and free again
        pass


def test_the_lock_of_a_dead_process_is_taken_over_with_a_warning(tmp_path, caplog):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "started": "then"}))
    with caplog.at_level(logging.WARNING, logger="amc_jax"):
        with workdir_lock(tmp_path) as path:
            assert json.loads(path.read_text())["pid"] == os.getpid()
    warn = [r.getMessage() for r in caplog.records if "stale" in r.getMessage()]
    assert len(warn) == 1 and f"pid {dead.pid}" in warn[0] and "is not running" in warn[0]


@pytest.mark.slow
def test_a_second_run_on_a_live_workdir_is_refused_at_once(tmp_path, sub_env):
    wd = tmp_path / "run"
    first = subprocess.Popen([sys.executable, str(TOY), "--workdir", str(wd), "--steps", "100000",
                              "--save-interval", "1000"], cwd=REPO, env=sub_env, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        metrics = wd / "metrics.jsonl"
        t0 = time.time()
        while not (metrics.is_file() and metrics.read_text().count("\n") >= 1):
            assert first.poll() is None, first.communicate()[1][-3000:]
            assert time.time() - t0 < 240
            time.sleep(0.05)
        t1 = time.time()
        second = run_py([TOY, "--workdir", wd, "--steps", "4"], sub_env)
        assert second.returncode == 1
        line = error_line(second.stderr)
        assert f"in use by pid {first.pid} on host {socket.gethostname()}" in line, line
        assert time.time() - t1 < 60  # refused before any training work (process start-up only)
        assert not (wd / "checkpoints" / "4").exists()
    finally:
        first.send_signal(signal.SIGTERM)
        out, err = first.communicate(timeout=120)
    assert first.returncode == 75, err[-3000:]
    assert (wd / LOCK_FILE).read_text() == ""  # released on exit
