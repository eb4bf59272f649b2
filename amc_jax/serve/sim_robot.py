"""The built-in simulator as the robot of a policy server: the closed-loop protocol through the socket.

    python -m amc_jax.serve.sim_robot --server ws://127.0.0.1:8000 --out DIR [--stream-wrench] [--set key=value]

The same closed loop as `python -m amc_jax.eval --protocol closed_loop --checkpoint DIR` (30 Hz control, 120 Hz
wrench, a new horizon every 50 steps, RTC updates at the checkpoint's offsets), with `RemoteRunner` in place of the
in-process `RTCRunner`: for a seed its scores equal the in-process ones (tests/serve). `--set` overrides the eval
config's closed-loop fields (`closed_loop.tasks=[plug] closed_loop.trials=5 closed_loop_oracle=expert`); the
server's own settings (Euler steps, force route) apply, so `num_steps` / `closed_loop_force` here do nothing.
`--stream-wrench` sends each 120 Hz sample as it is recorded (four unacknowledged messages per frame) instead of
with the next request. Outputs: closed_loop.md / .json / .png and eval_config.json (with the server's metadata).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import amc_jax._env  # noqa: F401  (CPU XLA flag before jax is imported)
from amc_jax.config import apply_overrides
from amc_jax.eval.cli import EvalConfig
from amc_jax.eval.cli import closed_loop_subtask_factory
from amc_jax.eval.closed_loop import run_closed_loop
from amc_jax.serve.client import RemoteRunner

__all__ = ["main", "run"]


def run(server: str, out: str | Path, ecfg: EvalConfig, *, stream_wrench: bool = False) -> dict:
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    runner = RemoteRunner(server, stream_wrench=stream_wrench)
    try:
        res = run_closed_loop(None, out_dir, ecfg.closed_loop, subtask_factory=closed_loop_subtask_factory(ecfg),
                              runner=runner)  # fmt: skip
    finally:
        runner.close()
    cfg = {"protocol": "closed_loop", "server": server, "stream_wrench": stream_wrench,
           "server_metadata": runner.metadata, "eval": dataclasses.asdict(ecfg)}  # fmt: skip
    (out_dir / "eval_config.json").write_text(json.dumps(cfg, indent=1, default=list))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m amc_jax.serve.sim_robot", description=__doc__.splitlines()[0])
    p.add_argument("--server", required=True, metavar="ws://HOST:PORT", help="a running `python -m amc_jax.serve`")
    p.add_argument("--out", required=True, help="output directory (markdown, JSON, PNG)")
    p.add_argument("--stream-wrench", action="store_true", help="send the 120 Hz samples between the requests")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="EvalConfig override, e.g. closed_loop.trials=5 (repeatable)")  # fmt: skip
    args = p.parse_args(argv)
    run(args.server, args.out, apply_overrides(EvalConfig(), args.overrides), stream_wrench=args.stream_wrench)
    print((Path(args.out) / "closed_loop.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
