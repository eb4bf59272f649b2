"""Benchmark the policy server: round-trip latency and server-side infer time per call, fresh chunk vs RTC update,
and the TCP step at an RTC splice against the step within a chunk.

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

Splice (issue 30 item 8). A robot executes targets 0..9 of the chunk, 10..19 of the update at offset 10, and so on:
at each offset i the executed path splices the update's target i onto the previous reply's target i - 1 (which the
update kept bit for bit, the RTC clamp). Per horizon the replies' targets are mapped to TCP positions (the built-in
robot's MuJoCo FK, mm per arm; another robot: the joint vector's L2 step) and the tool prints, pooled over both arms
and all horizons, the medians of

  within     a step between two consecutive targets of one reply (the executed steps that are no splice)
  splice     the step into the first target of an update, |p_new[i] - p_old[i-1]|, and its ratio to `within`
  committed  the step the previous reply would have taken there, |p_old[i] - p_old[i-1]|
  moved      how far the update moved that target, |p_new[i] - p_old[i]|

What bounds it: splice <= committed + moved (the triangle inequality), so splice / within is at most about
1 + moved / within. `moved` is the regenerated suffix's departure from the committed chunk at its first step, and
has two sources. (1) The conditioning: z_exec(i) is recomputed from the fixed z_M with the newest wrench, a rotation
of at most the force route's theta_max on the sphere (45 deg; with `--set use_force=false` it is z_M itself and this
source is gone). (2) The inpainting: the RTC clamp is hard (the committed prefix h < i enters every Euler step as data
at flow time 0, no soft guidance weights over a transition window) and the suffix is re-integrated from the
horizon's own initial noise in a context it was not first sampled in: the prefix clean instead of on its noise path,
under a per-token flow-time pattern (prefix 0, suffix t) that training never shows (it draws one t per example,
`training.losses.terms`). Only what the model learned about continuing a clean prefix keeps target i near target
i - 1. The offset sets how much of the chunk is such context (and, for (1), how many post-anchor wrench samples the
fast window holds). Random parameters bound nothing but the mechanics (their chunks barely depend on the context:
ratio ~1.0); a trained checkpoint (--checkpoint) measures what a policy does, and `--set use_force=false` separates
(2) from (1). Measured on the quickstart's tiny CPU checkpoints (issue 30; z_M 2400 steps, B2 100; 20 horizons of
random observations): 2.2x (B2) and 3.4x (z_M) within, rising with the offset (1.4-2.2x at 10, 3-5x at 40), and the
same with the force off (2.2x, 3.5x): the inpainting, not the force correction, moves the spliced target (13-20 mm
against 5-9 mm steps).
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


def horizon(client, md: dict, rng, camera_size: int) -> list[tuple[str, float, dict, int, np.ndarray]]:
    """One fresh chunk and its RTC updates: (kind, round trip ms, server_timing, rtc_offset, actions) per call."""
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
        out.append((kind, 1e3 * (time.perf_counter() - t), reply["server_timing"], int(reply["rtc_offset"]),
                    np.asarray(reply["actions"])))  # fmt: skip
    return out


def tcp_mapper(state_dim: int):
    """(targets (H, S) -> points (H, P, 3), unit): the built-in robot's TCPs in mm (P = 2 arms); another robot's
    joint vector as one point (its step is the joint-space L2, in rad)."""
    from amc_jax.conventions import STATE_DIM

    if state_dim != STATE_DIM:
        return (lambda a: np.asarray(a, np.float64)[:, None, :]), "rad (joint space)"
    from amc_jax.kinematics import Robot

    robot = Robot.builtin()

    def tcp(a):
        pos, _ = robot.fk_numpy(np.asarray(robot.qpos_from_state(np.asarray(a, np.float64))))
        return 1e3 * pos

    return tcp, "mm (TCP)"


def splice_steps(replies: list[tuple[int, np.ndarray]], tcp) -> dict[str, np.ndarray]:
    """The executed path of one horizon under RTC, from its replies [(rtc_offset, targets (H, S)), ...] in request
    order (the chunk at 0, then one update per offset): per-arm steps `within` (consecutive targets of one reply,
    its executed segment), and per update `splice` |p_new[i] - p_old[i-1]|, `committed` |p_old[i] - p_old[i-1]|,
    `moved` |p_new[i] - p_old[i]| (arrays pooled over the arms; see the module docstring)."""
    offs = [o for o, _ in replies]
    if offs[0] != 0 or offs != sorted(set(offs)):
        raise ValueError(f"replies must be the chunk (offset 0) and updates at increasing offsets, got {offs}")
    paths = [tcp(a) for _, a in replies]
    ends = [*offs[1:], len(replies[0][1])]
    out = {"within": [], "splice": [], "committed": [], "moved": [], "offset": []}
    for k, (lo, hi) in enumerate(zip(offs, ends)):
        p = paths[k]
        out["within"].append(np.linalg.norm(np.diff(p[lo:hi], axis=0), axis=-1).ravel())
        if k == 0:
            continue
        q = paths[k - 1]
        if not np.allclose(p[:lo], q[:lo]):
            raise ValueError(f"the update at offset {lo} changed executed targets (h < {lo}): not an RTC reply")
        for name, (x, y) in (("splice", (p[lo], q[lo - 1])), ("committed", (q[lo], q[lo - 1])),
                             ("moved", (p[lo], q[lo]))):  # fmt: skip
            out[name].append(np.linalg.norm(x - y, axis=-1).ravel())
        out["offset"].append(np.full(p.shape[1], lo))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


def splice_summary(horizons: list[list[tuple[int, np.ndarray]]], tcp, unit: str) -> dict:
    """Medians of `splice_steps` pooled over horizons and arms, the splice / within ratio overall and per offset."""
    parts = [splice_steps(h, tcp) for h in horizons]
    pooled = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    med = {k: float(np.median(pooled[k])) for k in ("within", "splice", "committed", "moved")}
    ratio = med["splice"] / med["within"] if med["within"] > 0 else float("nan")
    per_offset = {}
    for off in sorted(set(pooled["offset"].tolist())):
        sel = pooled["offset"] == off
        per_offset[int(off)] = float(np.median(pooled["splice"][sel])) / med["within"] if med["within"] > 0 else np.nan
    return {"unit": unit, "median": med, "splice_over_within": ratio, "splice_over_within_by_offset": per_offset,
            "n_within": int(pooled["within"].size), "n_splice": int(pooled["splice"].size)}  # fmt: skip


def summarize(rows: list[tuple]) -> dict:
    """Latency medians / p90 per call kind from `horizon` rows."""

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
            horizons = [horizon(c, md, rng, args.camera_size) for _ in range(args.calls)]
        rows = [r for h in horizons for r in h]
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)
    res = {"server": uri, "backend": md["backend"], "route": md["route"], "num_steps": md["num_steps"],
           "startup_s": startup, "camera_size": args.camera_size, "use_force": md["use_force"],
           **summarize(rows)}  # fmt: skip
    if len(md["rtc_offsets"]) > 1:
        tcp, unit = tcp_mapper(md["state_dim"])
        res["splice"] = splice_summary([[(r[3], r[4]) for r in h] for h in horizons], tcp, unit)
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
    if "splice" in res:
        sp = res["splice"]
        m = sp["median"]
        by = ", ".join(f"{o}: {r:.2f}x" for o, r in sp["splice_over_within_by_offset"].items())
        print(f"RTC splice, {sp['unit']} per step, medians over {sp['n_within']} steps within chunks and "
              f"{sp['n_splice']} splices (use_force {res['use_force']}): within {m['within']:.3g}, splice "
              f"{m['splice']:.3g} = {sp['splice_over_within']:.2f}x within (by offset {by}); there the committed "
              f"chunk's own step {m['committed']:.3g}, the update moved the target {m['moved']:.3g}")  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
