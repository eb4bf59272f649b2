"""SIGTERM / SIGINT in the entry points without a training loop (eval, labels), and before serving or the first
quickstart stage: rc 75 and one line within seconds (issue 31.4), instead of rc 143 (SIGINT: a traceback) and no word.

Each process runs the real `python -m MODULE` entry (`runpy`, as `-m` does) with the work it would do replaced by a
sleep, so that the signal arrives while the command is busy, not while it is failing on a missing checkpoint."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from .conftest import REPO

# module, what to replace (module, attribute) with the sleep, the `when` of the line
CASES = {
    "eval": ("amc_jax.eval", ("amc_jax.eval.cli", "main"), "before it finished"),
    "labels": ("amc_jax.labels", ("amc_jax.labels.cli", "main"), "before it finished"),
    "serve": ("amc_jax.serve", ("amc_jax.serve.server", "run"), "during start-up, before serving"),
    "quickstart": (
        "amc_jax.quickstart",
        ("amc_jax.config", "load_config"),
        "during start-up, before the training loop",
    ),
}

SCRIPT = """
import importlib, runpy, sys, time
mod, (target, attr), args = sys.argv[1], sys.argv[2].split(":"), sys.argv[3:]
def busy(*args, **kwargs):
    print("busy", flush=True)
    time.sleep(60)
    raise SystemExit(3)
setattr(importlib.import_module(target), attr, busy)
sys.argv = [mod, *args]
runpy.run_module(mod, run_name="__main__", alter_sys=True)
"""
ARGS = {"serve": ["--checkpoint", "x", "--port", "0"], "quickstart": ["--workdir", "WD"]}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("name", list(CASES))
def test_a_signal_while_an_entry_point_works_exits_75_with_one_line(tmp_path, sub_env, name, sig):
    mod, (target, attr), when = CASES[name]
    args = [str(tmp_path / "qs") if a == "WD" else a for a in ARGS.get(name, [])]
    cmd = [sys.executable, "-c", SCRIPT, mod, f"{target}:{attr}", *args]
    proc = subprocess.Popen(cmd, cwd=REPO, env=sub_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    line = proc.stdout.readline()  # past the imports, inside the command's work
    assert line.strip() == "busy", proc.communicate(timeout=30)[1][-3000:]
    t0 = time.time()
    os.killpg(proc.pid, sig)  # the whole group, as a scheduler sends it
    _, err = proc.communicate(timeout=30)
    assert time.time() - t0 < 10
    assert proc.returncode == 75, err[-3000:]
    assert "Traceback" not in err
    assert err.strip().splitlines() == [
        f"python -m {mod}: interrupted by {sig.name} {when}: nothing was saved; rerun the same command"
    ], err[-3000:]


REARM = """
import sys, time
from amc_jax import entry
entry.exit_on_startup_signals("prog")
entry.startup_over()  # a stage's training loop ran (its own handler saved and exited, or it finished)
entry.exit_on_startup_signals("prog", when="after stage zt", saved="the stages up to zt are saved in WD")
print("busy", flush=True)
time.sleep(60)
"""


def test_between_quickstart_stages_a_signal_exits_75_saying_what_is_kept(sub_env):
    """The quickstart re-arms the start-up handler after each stage: between two stages' loops a group signal ends
    it at once with rc 75 and a line saying which stages are kept (not the default rc 143 and no word)."""
    proc = subprocess.Popen([sys.executable, "-c", REARM], cwd=REPO, env=sub_env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    assert proc.stdout.readline().strip() == "busy", proc.communicate(timeout=30)[1][-3000:]
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 75, err[-3000:]
    assert err.strip().splitlines() == [
        "prog: interrupted by SIGTERM after stage zt: the stages up to zt are saved in WD; rerun the same command"
    ]
