"""The built-in simulator as the robot of a policy server: the closed-loop protocol through the socket.

    python -m amc_jax.serve.sim_robot --server ws://127.0.0.1:8000 --out DIR [--stream-wrench] [--set key=value]

The same closed loop as `python -m amc_jax.eval --protocol closed_loop --checkpoint DIR` (30 Hz control, 120 Hz
wrench, a new horizon every 50 steps, RTC updates at the checkpoint's offsets), with `RemoteRunner` in place of the
in-process `RTCRunner`: for a seed its scores equal the in-process ones (tests/serve). `--set` overrides the eval
config's closed-loop fields (`closed_loop.tasks=[plug] closed_loop.trials=5 closed_loop_oracle=expert`); the
server's own settings (Euler steps, force route) apply, so `num_steps` / `closed_loop_force` here do nothing.
`--stream-wrench` sends each 120 Hz sample as it is recorded (four unacknowledged messages per frame) instead of
with the next request. A progress bar counts the episodes (with the median round trip so far; `--no-progress` hides
it), and a latency summary follows the table: per request kind (chunk, RTC update) the round trip measured here and
the server's own infer time, median / p95 / max. Outputs: closed_loop.md / .json / .png and eval_config.json (with
the server's metadata and the latency summary).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

import amc_jax._env  # noqa: F401  (CPU XLA flag before jax is imported)
from amc_jax.config import apply_overrides
from amc_jax.eval.cli import EvalConfig
from amc_jax.eval.cli import closed_loop_subtask_factory
from amc_jax.eval.closed_loop import run_closed_loop
from amc_jax.serve.client import RemoteRunner

__all__ = ["TimedRunner", "latency_summary", "latency_table", "main", "run"]

KINDS = ("chunk", "update")


class TimedRunner(RemoteRunner):
    """`RemoteRunner` that times every request's round trip (per kind) and drives a progress bar over episodes."""

    def __init__(self, uri: str, *, episodes: int, progress: bool = True, **kw):
        super().__init__(uri, **kw)
        from tqdm import tqdm

        self.round_trip_ms: dict[str, list[float]] = {k: [] for k in KINDS}
        self.server_ms: dict[str, list[float]] = {k: [] for k in KINDS}
        self._bar = tqdm(total=episodes, unit="episode", desc="sim_robot", disable=not progress, dynamic_ncols=True)
        self._started = 0

    def new_history(self):
        if self._started:
            self._bar.update(1)  # the previous episode is done
        self._started += 1
        return super().new_history()

    def _infer(self, msg: dict) -> np.ndarray:
        kind = "update" if msg.get("rtc_offset") else "chunk"
        t = time.perf_counter()
        out = super()._infer(msg)
        self.round_trip_ms[kind].append(1e3 * (time.perf_counter() - t))
        infer = (self.replies[-1].get("server_timing") or {}).get("infer_ms")
        if infer is not None:
            self.server_ms[kind].append(float(infer))
        self._bar.set_postfix_str(
            f"{sum(map(len, self.round_trip_ms.values()))} requests, chunk "
            f"{np.median(self.round_trip_ms['chunk'] or [np.nan]):.0f} ms",
            refresh=False,
        )
        return out

    def close(self) -> None:
        if self._started:
            self._bar.update(1)
        self._bar.close()
        super().close()


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms, np.float64)
    if not len(a):
        return {"n": 0}
    return {"n": int(len(a)), "median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)),
            "max_ms": float(a.max())}  # fmt: skip


def latency_summary(round_trip_ms: dict, server_ms: dict) -> dict:
    """{kind: {"round_trip": stats, "server_infer": stats}} with stats {n, median_ms, p95_ms, max_ms}."""
    return {k: {"round_trip": _stats(round_trip_ms.get(k, [])), "server_infer": _stats(server_ms.get(k, []))}
            for k in KINDS}  # fmt: skip


def latency_table(summary: dict) -> str:
    """The summary as markdown: one row per request kind."""
    lines = ["| request | n | round trip median / p95 / max (ms) | server infer median / p95 / max (ms) |",
             "|---|---:|---:|---:|"]  # fmt: skip

    def cell(s):
        return "-" if not s["n"] else f"{s['median_ms']:.1f} / {s['p95_ms']:.1f} / {s['max_ms']:.1f}"

    for kind, name in zip(KINDS, ("chunk", "RTC update")):
        s = summary[kind]
        lines.append(f"| {name} | {s['round_trip']['n']} | {cell(s['round_trip'])} | {cell(s['server_infer'])} |")
    return "\n".join(lines)


def run(server: str, out: str | Path, ecfg: EvalConfig, *, stream_wrench: bool = False,
        progress: bool = True) -> dict:  # fmt: skip
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    cl = ecfg.closed_loop
    runner = TimedRunner(server, episodes=len(cl.tasks) * cl.trials, progress=progress, stream_wrench=stream_wrench)
    try:
        res = run_closed_loop(
            None, out_dir, cl, subtask_factory=closed_loop_subtask_factory(ecfg), runner=runner, progress=False
        )  # its own bar counts episodes
    finally:
        runner.close()
    latency = latency_summary(runner.round_trip_ms, runner.server_ms)
    res["latency"] = latency
    cfg = {"protocol": "closed_loop", "server": server, "stream_wrench": stream_wrench,
           "server_metadata": runner.metadata, "eval": dataclasses.asdict(ecfg), "latency": latency}  # fmt: skip
    (out_dir / "eval_config.json").write_text(json.dumps(cfg, indent=1, default=list))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m amc_jax.serve.sim_robot", description=__doc__.splitlines()[0])
    p.add_argument("--server", required=True, metavar="ws://HOST:PORT", help="a running `python -m amc_jax.serve`")
    p.add_argument("--out", required=True, help="output directory (markdown, JSON, PNG)")
    p.add_argument("--stream-wrench", action="store_true", help="send the 120 Hz samples between the requests")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="EvalConfig override, e.g. closed_loop.trials=5 (repeatable)")  # fmt: skip
    args = p.parse_args(argv)
    res = run(args.server, args.out, apply_overrides(EvalConfig(), args.overrides), stream_wrench=args.stream_wrench,
              progress=not args.no_progress)  # fmt: skip
    print((Path(args.out) / "closed_loop.md").read_text())
    print("latency (this client, through the socket):")
    print(latency_table(res["latency"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
