"""Benchmark the policy server: round-trip latency and server-side infer time per call, fresh chunk vs RTC update.

    # a random tiny checkpoint, served by a child process on loopback (JAX backend), 20 horizons
    python tools/bench_serve.py --variant tiny --calls 20
    # a trained checkpoint, torch backend, extra server options
    python tools/bench_serve.py --checkpoint runs/b2 --backend torch --set num_steps=10
    # an already running server (python -m amc_jax.serve ...)
    python tools/bench_serve.py --server ws://127.0.0.1:8000
    # the paper variant on a GPU machine (server and client there, loopback; ~14 GB random checkpoint written first)
    XLA_PYTHON_CLIENT_PREALLOCATE=false python tools/bench_serve.py --variant paper --calls 10 --camera-size 224

One horizon = a fresh chunk (prompt, state, every camera at --camera-size, 4 wrench samples: the VLM prefix, z_M,
z_exec(0) and the Euler loop) followed by one RTC update per offset > 0 (40 wrench samples each: z_exec(i) from the
fixed z_M and the suffix regenerated over the cached prefix). Per kind: the round trip measured by the client (send
to reply decoded: encoding, loopback, queueing, decoding included) and the server's own `infer_ms` (request parsed
to reply built), median and p90 over --calls horizons after --warmup ones, plus the server's encode / force /
denoise medians. A random checkpoint (--variant) times the same graph a trained one runs (values do not matter).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def random_checkpoint(variant: str, out: Path, seed: int = 0) -> Path:
    """A checkpoint of `configs/zm.py:<variant>` with random params, written as the trainer writes one."""
    import jax.numpy as jnp
    import optax

    from amc_jax.config import config_to_dict
    from amc_jax.config import load_config
    from amc_jax.data.norm import KeyStats
    from amc_jax.data.norm import NormStats
    from amc_jax.nn import get_variant
    from amc_jax.nn.policy import model_from_config
    from amc_jax.nn.policy import policy_param_shapes
    from amc_jax.paths import flatten
    from amc_jax.tokenizer import tokenizer_asset
    from amc_jax.training.checkpoints import Checkpointer
    from amc_jax.training.state import TrainState
    from amc_jax.weights import unflatten

    cfg = load_config(str(REPO / "configs" / f"zm.py:{variant}"))  # route amc: the AMCPolicy of the variant
    shapes = policy_param_shapes(model_from_config(get_variant(cfg.model_variant)))
    rs = np.random.default_rng(seed)
    flat = {k: rs.standard_normal(s.shape, dtype=np.float32) * np.float32(0.02) for k, s in flatten(shapes).items()}

    def ks(d, lo, hi):
        lo, hi = np.full(d, lo), np.full(d, hi)
        return KeyStats(q01=lo, q99=hi, mean=(lo + hi) / 2, std=(hi - lo) / 4)

    stats = NormStats({"state": ks(16, -1.5, 1.5), "actions": ks(16, -0.3, 0.3), "wrench": ks(6, -20, 20)})
    state = TrainState(step=jnp.int32(1), params=unflatten(flat), opt_state={}, ema_params=None, tx=optax.identity())
    ck = Checkpointer(out / "checkpoints", async_save=False)
    ck.save(state, assets={"config": config_to_dict(cfg), "norm_stats": stats.to_json(),
                           "tokenizer": tokenizer_asset(cfg.data.tokenizer)})  # fmt: skip
    ck.wait()
    ck.close()
    return out


def start_server(checkpoint: Path, backend: str, sets: list[str], timeout: float = 900.0):
    cmd = [sys.executable, "-m", "amc_jax.serve", "--checkpoint", str(checkpoint), "--port", "0", "--backend",
           backend, "--set", "host=127.0.0.1", *[a for s in sets for a in ("--set", s)]]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    t0 = time.monotonic()
    for line in proc.stdout:
        if "amc_jax.serve: serving" in line:
            return proc, line.rsplit(" on ", 1)[1].strip(), time.monotonic() - t0
        if time.monotonic() - t0 > timeout:
            break
    proc.kill()
    raise SystemExit(f"the server did not start (exit code {proc.poll()}): {' '.join(cmd)}")


def horizon(client, md: dict, rng, camera_size: int) -> list[tuple[str, float, dict]]:
    """One fresh chunk and its RTC updates: (kind, round trip ms, server_timing) per call."""
    sd, sk, wk = md["state_dim"], md["state_key"], md["wrench_key"]
    cams = {k: rng.integers(0, 256, (camera_size, camera_size, 3), dtype=np.uint8) for k in md["cameras"]}
    obs = {"prompt": "move the right arm up", sk: rng.uniform(-0.5, 0.5, sd).astype(np.float32), "reset": True, **cams}
    reqs = [("chunk", obs)]
    prev = 0
    for off in md["rtc_offsets"][1:]:
        reqs.append(("update", {"rtc_offset": off, sk: obs[sk]}))
        if md["use_force"]:
            reqs[-1][1][wk] = rng.normal(0, 5, (4 * (off - prev), 2, 6)).astype(np.float32)
        prev = off
    if md["use_force"]:
        obs[wk] = rng.normal(0, 5, (4, 2, 6)).astype(np.float32)
    out = []
    for kind, msg in reqs:
        t = time.perf_counter()
        reply = client.infer(msg)
        out.append((kind, 1e3 * (time.perf_counter() - t), reply["server_timing"]))
    return out


def summarize(rows: list[tuple[str, float, dict]]) -> dict:
    def stats(xs):
        xs = sorted(xs)
        return {"median": statistics.median(xs), "p90": float(np.percentile(xs, 90)), "n": len(xs)}

    res = {}
    for kind in ("chunk", "update"):
        r = [x for x in rows if x[0] == kind]
        if not r:
            continue
        res[kind] = {"round_trip_ms": stats([x[1] for x in r]), "server_infer_ms": stats([x[2]["infer_ms"] for x in r])}
        for part in ("encode_ms", "force_ms", "denoise_ms"):
            vals = [x[2][part] for x in r if part in x[2]]
            if vals:
                res[kind][part] = statistics.median(vals)
    return res


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", type=Path, help="a trained checkpoint directory")
    src.add_argument("--variant", default="tiny", help="a random checkpoint of configs/zm.py:VARIANT (default)")
    src.add_argument("--server", help="an already running server ws://HOST:PORT")
    ap.add_argument("--backend", default="jax", choices=("jax", "torch"))
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE", help="ServeConfig")
    ap.add_argument("--calls", type=int, default=20, help="timed horizons (each: 1 chunk + one update per offset)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--camera-size", type=int, default=224, help="side of the square camera images sent")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = ap.parse_args(argv)

    from amc_jax.serve.client import PolicyClient

    proc, startup, tmp = None, None, None
    if args.server:
        uri = args.server
    else:
        ckpt = args.checkpoint
        if ckpt is None:
            tmp = tempfile.TemporaryDirectory(prefix="bench_serve_")
            ckpt = random_checkpoint(args.variant, Path(tmp.name))
        proc, uri, startup = start_server(ckpt, args.backend, args.sets)
    try:
        rng = np.random.default_rng(0)
        with PolicyClient(uri) as c:
            md = c.metadata
            for _ in range(args.warmup):
                horizon(c, md, rng, args.camera_size)
            rows = [r for _ in range(args.calls) for r in horizon(c, md, rng, args.camera_size)]
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)
    res = {"server": uri, "backend": md["backend"], "route": md["route"], "num_steps": md["num_steps"],
           "startup_s": startup, "camera_size": args.camera_size, **summarize(rows)}  # fmt: skip
    print(f"policy server ({res['backend']}, route {res['route']}, {res['num_steps']} Euler steps, "
          f"{len(md['cameras'])} cameras at {args.camera_size}px, {args.calls} horizons)")  # fmt: skip
    if startup is not None:
        print(f"  server start-up incl. warm-up compile: {startup:.1f} s")
    print("| call | round trip median / p90 (ms) | server infer median / p90 (ms) | encode | force | denoise |")
    print("|---|---:|---:|---:|---:|---:|")
    for kind in ("chunk", "update"):
        if kind in res:
            r = res[kind]
            rt, si = r["round_trip_ms"], r["server_infer_ms"]
            parts = " | ".join(f"{r.get(p, float('nan')):.1f}" for p in ("encode_ms", "force_ms", "denoise_ms"))
            name = "fresh chunk" if kind == "chunk" else "RTC update"
            print(f"| {name} | {rt['median']:.1f} / {rt['p90']:.1f} | {si['median']:.1f} / {si['p90']:.1f} | {parts} |")
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
