"""Multi-host training code paths on CPU: N `jax.distributed` processes over loopback, gloo collectives.

    python tools/multihost_cpu.py --num-processes 2 [--devices-per-process 2] [--fsdp 2] [--steps 2] [--out DIR]

The launcher spawns N workers on 127.0.0.1 (a free port), each with `JAX_PLATFORMS=cpu` and
`--xla_force_host_platform_device_count=D`, then one single-process reference with N*D devices. Every worker:

  1. `jax.distributed.initialize` with gloo CPU collectives; builds the ('data', 'fsdp') mesh over all N*D global
     devices (`amc_jax.training.sharding.make_mesh`);
  2. builds the tiny z_M train state with the project's init path (`amc_jax.nn.routes.build_model`, stage mask,
     `optim.make_optimizer`, `init_train_state`), with the FSDP threshold lowered so that parameters really are
     split over the fsdp axis (hence across processes);
  3. reads its own disjoint shard of the fake data (`make_dataset(..., shard_index=process_index, shard_count=N)`)
     and assembles global arrays with `amc_jax.data.to_global` (`make_array_from_process_local_data`);
  4. runs `--steps` jitted train steps (`jit_train_step`), saves an orbax checkpoint from every process
     (`Checkpointer`, params + train state + per-process grain iterator state + assets), restores it onto a fresh
     abstract sharded state and compares every addressable shard bit for bit, and checks the restored data iterator
     continues at the next batch.

The reference builds the same global batches from all shards in one process and runs the same steps on the same
mesh shape; the launcher compares its losses with the workers'. Each process writes `OUT/result_<id>.json`
(`result_ref.json` for the reference) and the launcher `OUT/summary.json`; it exits 0 only if every check passes.
`--via-train` instead has every process run the CLI's own `amc_jax.train.train` on one shared work directory and
checks that the stage finishes, checkpoints once, and logs one metrics line a step.
Children are killed after `--timeout` seconds per phase (and the others soon after one fails), so a wedged collective
never hangs the caller.

Axis legend: B global batch, b = B // N per-process batch.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FAST = {"xla_backend_optimization_level": 0}  # the tiny model compiles several times faster on CPU
LOSS_RTOL = 1e-4  # same math, different reduction trees across processes


# ----------------------------------------------------------------------------------------------- worker side
def _setup_env(devices: int) -> None:
    """Before jax is imported: CPU platform, D fake devices, the MJX-on-CPU flag the project sets everywhere."""
    os.environ["JAX_PLATFORMS"] = "cpu"
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    flags.append(f"--xla_force_host_platform_device_count={devices}")
    if not any("xla_cpu_use_fusion_emitters" in f for f in flags):
        flags.append("--xla_cpu_use_fusion_emitters=false")
    os.environ["XLA_FLAGS"] = " ".join(flags)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def _build(args):
    """The tiny z_M stage as `amc_jax.train` builds it: (cfg, policy, init_params, mask, tx, lr_fn)."""
    from amc_jax import config as config_lib
    from amc_jax.nn.routes import build_model
    from amc_jax.training import optim
    from amc_jax.training.model_view import LinenPolicy
    from amc_jax.training.stages import trainable_mask

    overrides = [f"batch_size={args.batch}", f"fsdp={args.fsdp}", "progress=false", "tensorboard=false"]
    cfg = config_lib.load_config(str(REPO / "configs" / "zm.py:tiny"), overrides)
    model, init_params, shapes = build_model(cfg)
    mask = trainable_mask(shapes, cfg.stage)
    lr_fn = optim.make_schedule(cfg.schedule)
    tx = optim.make_optimizer(lr_fn, mask, cfg.optim)
    return cfg, LinenPolicy(model), init_params, mask, tx, lr_fn, model.config.vocab_size


def _shard_iterator(cfg, vocab_size: int, shard_index: int, shard_count: int):
    from amc_jax.data import make_dataset

    ds = make_dataset(
        cfg.data, split="train", seed=cfg.seed, global_batch=cfg.batch_size, shard_index=shard_index,
        shard_count=shard_count,
    )  # fmt: skip
    # As amc_jax.train._dataset: fake token ids come from the PaliGemma vocabulary, fold them into the model's.
    ds = ds.map(lambda b: {**b, "tokenized_prompt": (b["tokenized_prompt"] % vocab_size).astype("int32")})
    return iter(ds)


def _rows_of(arr) -> list[int]:
    """Global batch rows held by this process's devices (sorted, deduplicated)."""
    rows = set()
    for s in arr.addressable_shards:
        sl = s.index[0]
        rows.update(range(*sl.indices(arr.shape[0])))
    return sorted(rows)


def _local_view(arr):
    """This process's rows of a batch-sharded global array, as numpy in global row order."""
    import numpy as np

    parts = {}
    for s in arr.addressable_shards:
        start = s.index[0].indices(arr.shape[0])[0]
        parts.setdefault(start, np.asarray(s.data))
    return np.concatenate([parts[k] for k in sorted(parts)], axis=0)


def _param_stats(params) -> dict:
    """Global (all-process) sum and sum of squares of every leaf, jitted to a replicated result."""
    import jax
    import jax.numpy as jnp

    @jax.jit
    def stats(p):
        leaves = [x.astype(jnp.float32) for x in jax.tree.leaves(p)]
        return jnp.stack([sum(jnp.sum(x) for x in leaves), sum(jnp.sum(x * x) for x in leaves)])

    s = jax.device_get(stats(params))
    return {"sum": float(s[0]), "sumsq": float(s[1])}


def _sharding_report(sharding, mesh) -> dict:
    """How many parameter leaves are split over 'fsdp', and whether those splits cross process boundaries."""
    import jax

    from amc_jax.training import sharding as shd

    leaves = jax.tree.leaves(sharding.params)
    split = [s for s in leaves if shd.FSDP_AXIS in tuple(a for a in s.spec if a is not None)]
    # Along the fsdp axis of each data row, the devices of a sharded leaf belong to these processes.
    procs_per_fsdp_group = {len({d.process_index for d in row}) for row in mesh.devices}
    return {
        "param_leaves": len(leaves),
        "fsdp_sharded_leaves": len(split),
        "processes_per_fsdp_group": sorted(procs_per_fsdp_group),
        "mesh_shape": dict(mesh.shape),
        "mesh_process_grid": [[d.process_index for d in row] for row in mesh.devices],
    }


def _train(args, mesh, *, shard_iters, process_count: int, process_index: int) -> dict:
    """Init + steps. `shard_iters`: this process's iterator (multi-process) or all N shard iterators (reference)."""
    import jax
    import numpy as np

    from amc_jax.data import to_global
    from amc_jax.training import sharding as shd
    from amc_jax.training.state import init_train_state
    from amc_jax.training.step import StageStep
    from amc_jax.training.step import jit_train_step

    cfg, policy, init_params, mask, tx, lr_fn, _ = args.built
    rng = jax.random.key(cfg.seed)
    init_rng, step_rng = jax.random.split(rng)
    t0 = time.perf_counter()
    state, sharding = init_train_state(
        init_params, tx, init_rng, mesh, min_fsdp_bytes=args.min_fsdp_bytes, compiler_options=FAST
    )
    stage = StageStep(loss=cfg.loss, mask=mask, lr_fn=lr_fn)
    step_fn = jit_train_step(policy, stage, mesh, sharding, compiler_options=FAST)
    data_sharding = shd.batch_sharding(mesh)
    out = {"losses": [], "frame_index": [], "rows": [], "local_rows_match": [], **_sharding_report(sharding, mesh)}
    with jax.set_mesh(mesh):
        for _ in range(args.steps):
            host = [next(it) for it in shard_iters]
            if process_count > 1:
                (local,) = host
                batch = to_global(local, mesh, data_sharding)
                out["local_rows_match"].append(
                    all(
                        np.array_equal(_local_view(g), np.asarray(x))
                        for g, x in zip(jax.tree.leaves(batch), jax.tree.leaves(local))
                    )
                )
            else:  # the reference: the global batch is the shards in process order
                local = jax.tree.map(lambda *xs: np.concatenate(xs, 0), *host)
                batch = shd.shard_batch(local, mesh)
            out["rows"].append(_rows_of(batch["state"]))
            out["frame_index"].append([int(v) for v in np.asarray(local["frame_index"])])
            state, metrics = step_fn(state, batch, step_rng)
            out["losses"].append(float(jax.device_get(metrics["loss"])))
    out["train_seconds"] = time.perf_counter() - t0
    out["params"] = _param_stats(state.params)
    return out, state, sharding


def _checkpoint_roundtrip(args, mesh, state, sharding, data_iter, workdir: Path) -> dict:
    """Save from every process, restore onto a fresh abstract state, compare addressable shards bit for bit."""
    import jax
    import numpy as np

    from amc_jax.paths import flatten
    from amc_jax.training.checkpoints import Checkpointer
    from amc_jax.training.state import abstract_train_state

    cfg, _, init_params, _, tx, _, vocab = args.built
    ckdir = workdir / "checkpoints"
    ck = Checkpointer(ckdir, async_save=args.async_save)
    saved = ck.save(state, data_iterator=data_iter, assets={"who": "multihost_cpu", "steps": args.steps})
    ck.close()
    next_frames = [int(v) for v in next(data_iter)["frame_index"]]

    like, like_sh = abstract_train_state(init_params, tx, mesh, min_fsdp_bytes=args.min_fsdp_bytes)
    fresh_iter = _shard_iterator(cfg, vocab, jax.process_index(), jax.process_count())
    ck2 = Checkpointer(ckdir, async_save=False)
    restored, assets = ck2.restore(like, like_sh, data_iterator=fresh_iter)
    ck2.close()
    resumed_frames = [int(v) for v in next(fresh_iter)["frame_index"]]

    a, b = flatten(state.params), flatten(restored.params)
    mismatched, wrong_sharding = [], []
    for k in a:
        if b[k].sharding != a[k].sharding:
            wrong_sharding.append(k)
        sa = {tuple((s.start, s.stop) for s in sh.index): np.asarray(sh.data) for sh in a[k].addressable_shards}
        sb = {tuple((s.start, s.stop) for s in sh.index): np.asarray(sh.data) for sh in b[k].addressable_shards}
        if sa.keys() != sb.keys() or any(sa[i].tobytes() != sb[i].tobytes() for i in sa):
            mismatched.append(k)
    opt_equal = all(
        np.asarray(sx.data).tobytes() == np.asarray(sy.data).tobytes()
        for x, y in zip(jax.tree.leaves(state.opt_state), jax.tree.leaves(restored.opt_state), strict=True)
        for sx, sy in zip(x.addressable_shards, y.addressable_shards, strict=True)
    )
    return {
        "saved": bool(saved),
        "checkpoint_steps": sorted(int(p.name) for p in ckdir.iterdir() if p.name.isdigit()),
        "checkpoint_items": sorted(p.name for p in (ckdir / str(args.steps)).iterdir()),
        "restored_step": int(jax.device_get(restored.step)),
        "restored_assets": assets,
        "params_equal": not mismatched,
        "params_mismatched": mismatched[:10],
        "shardings_equal": not wrong_sharding,
        "shardings_mismatched": wrong_sharding[:10],
        "opt_state_equal": opt_equal,
        "restored_params": _param_stats(restored.params),
        "data_resume_ok": next_frames == resumed_frames,
        "next_frame_index": next_frames,
    }


class _Done(Exception):
    pass


def _via_train(args) -> dict:
    """The CLI's own path (`amc_jax.train.train`, i.e. `run_stage`) in every process, one shared work directory."""
    from amc_jax import config as config_lib
    from amc_jax.train import train

    overrides = [
        f"batch_size={args.batch}", f"fsdp={args.fsdp}", "log_interval=1", "progress=false", "tensorboard=false",
    ]  # fmt: skip
    cfg = config_lib.load_config(str(REPO / "configs" / f"zm.py:tiny,steps={args.steps}"), overrides)
    workdir = Path(args.workdir) / "train"
    res = train(cfg, workdir)
    lines = (workdir / "metrics.jsonl").read_text().splitlines() if (workdir / "metrics.jsonl").is_file() else []
    return {
        "step": res.step,
        "checkpoint_steps": sorted(int(p.name) for p in res.checkpoint_dir.iterdir() if p.name.isdigit()),
        "metrics_lines": len(lines),
        "metrics": [json.loads(x) for x in lines],
    }


def worker(args) -> int:
    result: dict = {"process_id": args.process_id, "ok": False}
    out_file = Path(args.out) / (f"result_{args.process_id}.json" if args.process_id >= 0 else "result_ref.json")
    try:
        _setup_env(args.devices_per_process)
        import jax

        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        if args.process_id >= 0:
            jax.distributed.initialize(
                coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id,
                initialization_timeout=args.init_timeout, heartbeat_timeout_seconds=30, shutdown_timeout_seconds=30,
            )  # fmt: skip
        from amc_jax.training import sharding as shd

        result.update(
            process_index=jax.process_index(), process_count=jax.process_count(), device_count=jax.device_count(),
            local_device_count=jax.local_device_count(), jax_version=jax.__version__,
            collectives=jax.config.values["jax_cpu_collectives_implementation"],
        )  # fmt: skip
        if args.via_train:
            result["via_train"] = _via_train(args)
            result["ok"] = True
            raise _Done
        args.built = _build(args)
        cfg, vocab = args.built[0], args.built[-1]
        mesh = shd.make_mesh(args.fsdp)
        n = args.num_processes
        if args.process_id >= 0:
            iters = [_shard_iterator(cfg, vocab, jax.process_index(), jax.process_count())]
        else:
            iters = [_shard_iterator(cfg, vocab, i, n) for i in range(n)]
        train_out, state, sharding = _train(
            args, mesh, shard_iters=iters, process_count=jax.process_count(), process_index=jax.process_index()
        )
        result.update(train_out)
        if args.process_id >= 0 and not args.skip_checkpoint:
            result["checkpoint"] = _checkpoint_roundtrip(args, mesh, state, sharding, iters[0], Path(args.workdir))
        result["ok"] = True
    except _Done:
        pass
    except Exception as e:  # noqa: BLE001 - reported in the JSON, the launcher decides
        result["error"] = f"{type(e).__name__}: {e}"
        result["traceback"] = traceback.format_exc()
    out_file.write_text(json.dumps(result, indent=1))
    if args.process_id >= 0 and result["ok"]:
        import jax

        jax.distributed.shutdown()
    return 0 if result["ok"] else 1


# --------------------------------------------------------------------------------------------- launcher side
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kill(procs) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)  # each child leads its own session: this reaches only its tree
            except ProcessLookupError:
                pass
    for p in procs:
        p.wait()


def _spawn(args, process_id: int, devices: int, coordinator: str, out: Path, workdir: Path, log_name: str):
    cmd = [
        sys.executable, str(Path(__file__).resolve()), "--worker", "--process-id", str(process_id),
        "--num-processes", str(args.num_processes), "--devices-per-process", str(devices), "--fsdp", str(args.fsdp),
        "--steps", str(args.steps), "--batch", str(args.batch), "--min-fsdp-bytes", str(args.min_fsdp_bytes),
        "--coordinator", coordinator, "--out", str(out), "--workdir", str(workdir),
        "--init-timeout", str(args.init_timeout),
    ] + (["--async-save"] if args.async_save else []) + (["--via-train"] if args.via_train else [])  # fmt: skip
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }
    log = open(out / log_name, "w")  # noqa: SIM115 - closed by the launcher after wait
    p = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=REPO)
    p.log = log
    return p


def _wait(procs, deadline: float) -> str | None:
    """Wait for all; on the first failure give the others 20 s, then kill. Returns a reason string on trouble."""
    failed_at = None
    while True:
        codes = [p.poll() for p in procs]
        if all(c is not None for c in codes):
            break
        if failed_at is None and any(c not in (None, 0) for c in codes):
            failed_at = time.monotonic()
        if time.monotonic() > deadline or (failed_at is not None and time.monotonic() - failed_at > 20):
            _kill(procs)
            for p in procs:
                p.log.close()
            return "timeout" if failed_at is None else "killed after a sibling failed"
        time.sleep(0.2)
    for p in procs:
        p.log.close()
    bad = [i for i, p in enumerate(procs) if p.returncode != 0]
    return f"processes {bad} exited non-zero" if bad else None


def launch(args) -> dict:
    out = Path(args.out or tempfile.mkdtemp(prefix="multihost_cpu_")).absolute()
    out.mkdir(parents=True, exist_ok=True)
    workdir = out / "work"
    t0 = time.monotonic()
    coordinator = f"127.0.0.1:{free_port()}"
    procs = [
        _spawn(args, i, args.devices_per_process, coordinator, out, workdir, f"log_{i}.txt")
        for i in range(args.num_processes)
    ]
    trouble = _wait(procs, t0 + args.timeout)
    summary: dict = {"out": str(out), "multi_seconds": time.monotonic() - t0, "multi_trouble": trouble}
    if not args.no_reference:
        ref = _spawn(
            args, -1, args.num_processes * args.devices_per_process, coordinator, out, workdir / "ref", "log_ref.txt"
        )
        summary["ref_trouble"] = _wait([ref], time.monotonic() + args.timeout)
    summary["total_seconds"] = time.monotonic() - t0
    if args.via_train:
        summary.update(check_via_train(out, args.num_processes, args.steps))
    else:
        summary.update(check(out, args.num_processes, reference=not args.no_reference))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def load_results(out: Path, n: int) -> tuple[list[dict | None], dict | None]:
    def one(name):
        p = out / name
        return json.loads(p.read_text()) if p.is_file() else None

    return [one(f"result_{i}.json") for i in range(n)], one("result_ref.json")


def check_via_train(out: Path, n: int, steps: int) -> dict:
    """--via-train: every process finished the stage, one checkpoint, and the shared metrics log has one line a step."""
    res, _ = load_results(out, n)
    fails = [f"worker {i}: {'no result' if r is None else r.get('error')}" for i, r in enumerate(res)
             if r is None or not r["ok"]]  # fmt: skip
    for r in res:
        if r is None or not r["ok"]:
            continue
        v = r["via_train"]
        if v["step"] != steps or v["checkpoint_steps"] != [steps]:
            fails.append(
                f"worker {r['process_id']}: ended at step {v['step']} with checkpoints {v['checkpoint_steps']}"
            )
        if v["metrics_lines"] != steps:
            fails.append(
                f"metrics.jsonl has {v['metrics_lines']} lines for {steps} steps: every process appends to the shared "
                "log (amc_jax.training.metrics.MetricsLogger should write on jax.process_index() == 0 only)"
            )
            break
    return {"ok": not fails, "failures": fails}


def check(out: Path, n: int, reference: bool = True) -> dict:
    """Every check the tool promises, as {name: bool} plus `failures` (human-readable)."""
    res, ref = load_results(out, n)
    fails = []
    if any(r is None for r in res):
        fails.append(f"missing worker results: {[i for i, r in enumerate(res) if r is None]} (see {out}/log_*.txt)")
    for i, r in enumerate(res):
        if r is not None and not r["ok"]:
            fails.append(f"worker {i}: {r.get('error')}")
    good = [r for r in res if r is not None and r["ok"]]
    if len(good) == n:
        if sorted(r["process_index"] for r in good) != list(range(n)):
            fails.append("process indices are not 0..N-1")
        frames = [set(sum(r["frame_index"], [])) for r in good]
        if any(frames[i] & frames[j] for i in range(n) for j in range(i + 1, n)):
            fails.append("processes read overlapping samples")
        if not all(all(r["local_rows_match"]) for r in good):
            fails.append("a process's global-array rows differ from its local batch")
        if len({json.dumps(r["losses"]) for r in good}) != 1:
            fails.append(f"processes disagree on the loss: {[r['losses'] for r in good]}")
        for r in good:
            c = r.get("checkpoint", {})
            for key in ("params_equal", "shardings_equal", "opt_state_equal", "data_resume_ok"):
                if not c.get(key):
                    fails.append(f"worker {r['process_id']}: checkpoint {key} is false")
        if reference and ref is not None and ref["ok"]:
            order = sorted(good, key=lambda r: r["rows"][0][0])
            if [x for r in order for x in r["frame_index"][0]] != ref["frame_index"][0]:
                fails.append("the reference's global batch is not the processes' shards in row order")
            for a, b in zip(good[0]["losses"], ref["losses"]):
                if abs(a - b) > LOSS_RTOL * max(abs(b), 1e-6):
                    fails.append(f"multi-process loss {good[0]['losses']} != single-process {ref['losses']}")
                    break
    if reference and (ref is None or not ref["ok"]):
        fails.append(f"reference failed: {None if ref is None else ref.get('error')}")
    return {"ok": not fails, "failures": fails}


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-processes", type=int, default=2)
    p.add_argument("--devices-per-process", type=int, default=2)
    p.add_argument("--fsdp", type=int, default=2, help="fsdp axis size of the ('data', 'fsdp') mesh")
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("--batch", type=int, default=8, help="global batch")
    p.add_argument("--min-fsdp-bytes", type=int, default=1024, help="FSDP threshold (low: tiny leaves get split)")
    p.add_argument("--out", default=None, help="result directory (default: a fresh temp dir)")
    p.add_argument(
        "--timeout",
        type=float,
        default=240.0,
        help="seconds per phase (the N workers, then the reference) before its children are killed",
    )
    p.add_argument("--init-timeout", type=int, default=60, help="jax.distributed.initialize timeout (s)")
    p.add_argument("--async-save", action="store_true", help="orbax async checkpointing in the workers")
    p.add_argument("--no-reference", action="store_true")
    p.add_argument(
        "--via-train", action="store_true",
        help="instead: every process runs amc_jax.train.train (the CLI path) on one shared workdir; no checks",
    )  # fmt: skip
    # worker-only
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--process-id", type=int, default=-1, help=argparse.SUPPRESS)
    p.add_argument("--coordinator", default=None, help=argparse.SUPPRESS)
    p.add_argument("--workdir", default=None, help=argparse.SUPPRESS)
    p.add_argument("--skip-checkpoint", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.num_processes < 1 or args.devices_per_process < 1:
        p.error("--num-processes and --devices-per-process must be >= 1")
    total = args.num_processes * args.devices_per_process
    if total % args.fsdp:
        p.error(f"--fsdp {args.fsdp} does not divide the {total} global devices")
    if args.batch % total:
        p.error(f"--batch {args.batch} is not divisible by the {total} global devices")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    if args.worker:
        return worker(args)
    summary = launch(args)
    print(json.dumps(summary, indent=1))
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
