"""A stand-in for `python` in experiments/sim_small/run.sh tests (tests/test_run_sh.py): every phase is fake and fast.

`-m amc_jax.train --config ...steps=N... --workdir W` trains N fake steps of STEP_S seconds, resuming from
W/checkpoints/step; it starts a fake compiler subprocess in its process group first (as XLA starts ptxas), which
writes W/compiler_got_TERM if it is signalled; SIGTERM saves the current step and exits 75 (as amc_jax.train), after
the compiler finished. `tools/matched_budget.py` prints "STEPS BATCH"; every other command is appended to
$FAKE_LOG and succeeds. Not a test module (no test_ prefix).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

STEP_S = float(os.environ.get("FAKE_STEP_S", "0.05"))
COMPILER = """
import signal, sys, time
signal.signal(signal.SIGTERM, lambda *a: (open(sys.argv[1], "w").write("TERM"), sys.exit(1)))
time.sleep(float(sys.argv[2]))
"""


def note(*words: str) -> None:
    with open(os.environ["FAKE_LOG"], "a") as f:
        f.write(" ".join(words) + "\n")


def train(args: list[str]) -> int:
    workdir = Path(args[args.index("--workdir") + 1])
    steps = int(re.search(r"steps=(\d+)", args[args.index("--config") + 1]).group(1))
    ckpt = workdir / "checkpoints"
    ckpt.mkdir(parents=True, exist_ok=True)
    step = int((ckpt / "step").read_text()) if (ckpt / "step").is_file() else 0
    note("train", workdir.name, "from", str(step))
    for a in args:  # the action encoding run.sh asked for (ACTION_MODE), if any
        if a.startswith("--set=data.action_mode="):
            note("train", workdir.name, "action_mode", a.split("=", 2)[2])
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    compiler = subprocess.Popen(
        [sys.executable, "-c", COMPILER, str(workdir / "compiler_got_TERM"), os.environ.get("FAKE_COMPILE_S", "0.3")]
    )
    (workdir / "started").write_text(str(os.getpid()))
    compiler.wait()  # the compile finishes whatever signal the trainer got meanwhile
    while step < steps:
        if stop:
            (ckpt / "step").write_text(str(step))
            note("train", workdir.name, "interrupted at", str(step))
            return 75
        time.sleep(STEP_S)
        step += 1
    (ckpt / "step").write_text(str(step))
    note("train", workdir.name, "done", str(step))
    return 0


def main(args: list[str]) -> int:
    if args[:2] == ["-m", "amc_jax.train"]:
        return train(args[2:])
    if args and args[0].endswith("matched_budget.py"):
        print("10 8")
        return 0
    if args and args[0] == "-":
        sys.stdin.read()
    note(*args)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
