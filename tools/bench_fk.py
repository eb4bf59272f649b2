"""FK and FK-labeling throughput: MuJoCo C loop vs MJX on CPU vs MJX on GPU (whatever this machine has).

    python tools/bench_fk.py [--batch 256] [--horizon 50] [--repeats 20] [--robot builtin] [--platforms auto]

Workload: `batch` horizons of H + 1 joint configurations each (the labeler's unit), i.e. batch * (H + 1) FK
configurations per call, random joint positions within the limits. Rows:
  * C mj_kinematics loop: Python loop over configurations calling MuJoCo's C `mj_kinematics`, TCP math
    vectorised in numpy afterwards (float64);
  * MJX FK: `jax.jit(Robot.fk)` (vmapped `mjx.kinematics`, base-frame TCP) on each JAX platform;
  * MJX FK + gate: `Labeler` (FK and the SPEC section 2 gate in one jit, input padded to its batch bucket:
    powers of two from 16 horizons), per arm labels for every horizon.
Times are medians over `repeats` calls after one warm-up call (compile time reported separately), with
`block_until_ready`. "configs/s" counts FK configurations, "horizons/s" labeled horizons.

End to end (`--e2e`, issue 29): FK labels at corpus scale through the labels CLI. A synthetic state-only dataset of
`--frames` frames (episodes of `--episode-len` frames, joint sweeps around a ready pose: moving and holding
stretches) is written with `amc_jax.lerobot.DatasetWriter` (timed, not part of the figures; `--dataset-dir DIR` keeps
it in DIR and a later run with the same --frames / --episode-len reuses it, no build), then `amc_jax.labels.cli.main`
labels it, its parts timed in place: parquet read (`read_states`), FK + gate (`label_dataset`: the states' copy to
the device, the labeler's batches and the labels' copy back), sidecar write (`write_sidecar`), the rest of the CLI
(fingerprint, limit check, counts, meta); beside them MJX FK alone over the same batches (FK vs gate split):

    python tools/bench_fk.py --e2e --warm                                        # CPU: 3,000 frames
    python tools/bench_fk.py --e2e --warm --frames 3070000 --label-batch 16384 --dataset-dir /tmp/fk3m  # the GPU

The cold run includes the labeler's compile (as a fresh `python -m amc_jax.labels` does); --warm repeats the CLI in
the same process (compiled), so the difference is the compile. The last line gives the whole run's wall time.

Runs unchanged on a CUDA machine (Python 3.12, jax 0.11) given the `mujoco` and `mujoco-mjx` wheels; on such a
machine MJX runs on both the GPU and the host CPU. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import amc_jax._env  # noqa: E402,F401  (MJX-on-CPU XLA flag before jax loads)
from amc_jax.kinematics import Robot  # noqa: E402
from amc_jax.labels import LabelConfig  # noqa: E402
from amc_jax.labels.labeler import Labeler  # noqa: E402


def _random_qpos(robot: Robot, rng, shape) -> np.ndarray:
    m = robot.model
    lo, hi = m.jnt_range.T.copy()
    free = ~m.jnt_limited.astype(bool)
    lo[free], hi[free] = -np.pi, np.pi
    q = np.tile(m.qpos0, shape + (1,))
    q[..., m.jnt_qposadr] = rng.uniform(lo, hi, size=shape + (m.njnt,))
    return q


def _median_time(fn, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times)


def c_loop_fk(robot: Robot, qpos: np.ndarray):
    m = robot.model
    d = mujoco.MjData(m)
    flat = qpos.reshape(-1, m.nq)
    bodies = np.concatenate([[robot._base_id], robot._tcp_ids])
    xpos = np.empty((len(flat), len(bodies), 3))
    xmat = np.empty((len(flat), len(bodies), 9))
    for i, q in enumerate(flat):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        xpos[i] = d.xpos[bodies]
        xmat[i] = d.xmat[bodies]
    r = xmat.reshape(len(flat), -1, 3, 3)
    rb, pb = r[:, 0], xpos[:, 0]
    p_tcp = xpos[:, 1:] + np.einsum("naij,aj->nai", r[:, 1:], robot._offsets)
    pos = np.einsum("nji,naj->nai", rb, p_tcp - pb[:, None])
    rot = np.einsum("nji,najk->naik", rb, r[:, 1:])
    return pos, rot


def _load_robot(arg: str) -> Robot:
    # a private instance per device: the shared built-in robot would keep its mjx.Model on the first device
    return Robot.builtin(shared=False) if arg == "builtin" else Robot.from_spec_arg(arg)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256, help="horizons per call")
    ap.add_argument("--horizon", type=int, default=50, help="steps per horizon (H + 1 configurations)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--robot", default="builtin", help="'builtin' or a robot spec file")
    ap.add_argument("--platforms", default="auto", help="comma list of jax platforms (cpu,gpu) or auto")
    ap.add_argument("--c-repeats", type=int, default=3, help="repeats of the (slow) C loop")
    ap.add_argument("--e2e", action="store_true", help="end to end through the labels CLI (module docstring)")
    ap.add_argument("--frames", type=int, default=3000, help="--e2e: frames of the synthetic dataset")
    ap.add_argument("--episode-len", type=int, default=300, help="--e2e: frames per episode")
    ap.add_argument("--label-batch", type=int, default=256, help="--e2e: the labels CLI's --batch")
    ap.add_argument("--workdir", default=None, help="--e2e: where the dataset goes (default: a temp dir, removed)")
    ap.add_argument("--keep", action="store_true", help="--e2e: keep the temp dataset")
    ap.add_argument(
        "--dataset-dir",
        default=None,
        help="--e2e: the synthetic dataset's directory, kept: built there if missing (or of other --frames / "
        "--episode-len), reused as is by a later run",
    )
    ap.add_argument("--warm", action="store_true", help="--e2e: run the CLI a second time (labeler compiled)")
    args = ap.parse_args(argv)
    if args.e2e:
        return e2e(args)

    n_blocks = 5 if args.horizon % 5 == 0 else 1
    cfg = LabelConfig(horizon=args.horizon, n_blocks=n_blocks)
    shape = (args.batch, args.horizon + 1)
    n_cfg = args.batch * (args.horizon + 1)
    rng = np.random.default_rng(0)
    base = _load_robot(args.robot)
    qpos = _random_qpos(base, rng, shape).astype(np.float32)

    if args.platforms == "auto":
        plats = ["cpu"] + [p for p in ("gpu", "cuda", "tpu") if _has(p)][:1]
    else:
        plats = [p.strip() for p in args.platforms.split(",") if p.strip()]

    rows = []
    first, med = _median_time(lambda: c_loop_fk(base, qpos), args.c_repeats)
    rows.append(("C mj_kinematics loop (FK)", "host CPU", None, med, n_cfg / med, None))

    for plat in plats:
        rows += _bench_platform(plat, args, cfg, qpos, n_cfg)

    print(
        f"\nbatch {args.batch} horizons x {args.horizon + 1} configurations = {n_cfg} FK configurations per call; "
        f"robot {args.robot} (nq={base.nq}, arms={base.arm_names}); jax {jax.__version__}, mujoco "
        f"{mujoco.__version__}; {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}\n"
    )
    print("| method | device | compile (s) | median (ms) | configs/s | horizons/s |")
    print("|---|---|---:|---:|---:|---:|")
    for name, dev, comp, med, cps, hps in rows:
        hz = f"{hps:,.0f}" if hps is not None else "-"
        cs = f"{comp:.2f}" if comp is not None else "-"
        print(f"| {name} | {dev} | {cs} | {med * 1e3:.2f} | {cps:,.0f} | {hz} |")
    return 0


def _bench_platform(plat: str, args, cfg: LabelConfig, qpos: np.ndarray, n_cfg: int) -> list[tuple]:
    dev = jax.devices(plat)[0]
    with jax.default_device(dev):
        robot = _load_robot(args.robot)
        robot.mjx_model  # noqa: B018  (puts the model on this device)
        x = jax.device_put(qpos, dev)
        fk = jax.jit(robot.fk)  # exact shape, no eager padding: the kernel's own speed
        first, med = _median_time(lambda: jax.block_until_ready(fk(x)), args.repeats)
        out = [(f"MJX FK ({plat})", dev.device_kind, first - med, med, n_cfg / med, None)]
        labeler = Labeler(robot, cfg)
        first, med = _median_time(lambda: jax.block_until_ready(labeler(x)), args.repeats)
        out.append((f"MJX FK + gate ({plat})", dev.device_kind, first - med, med, n_cfg / med, args.batch / med))
    return out


# ---------------------------------------------------------------------------------------------- end to end
READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], np.float32)  # one arm's ready pose


def synthetic_states(n: int, rng) -> np.ndarray:
    """(n, 16) built-in-robot states [q_L, g_L, q_R, g_R]: per arm a slow sweep of random joints (0.3 rad/s) that
    alternates with holds, grippers open; within the joint limits."""
    t = np.arange(n, dtype=np.float32) / 30.0
    s = np.zeros((n, 16), np.float32)
    for a, (j0, g) in enumerate(((0, 7), (8, 15))):
        q = np.tile(READY, (n, 1))
        for j in rng.choice(7, size=2, replace=False):
            phase = rng.uniform(0, 2 * np.pi)
            q[:, j] += 0.3 * np.sin(0.5 * t + phase + a) / 0.5 * (np.sin(0.2 * t + phase) > 0)
        s[:, j0 : j0 + 7] = q
        s[:, g] = 1.0
    return s


SYNTH_KEY = "bench_fk_synthetic"  # info.json record of what was built: a --dataset-dir with the same one is reused
SYNTH_VERSION = 1


def write_synthetic(root: Path, frames: int, episode_len: int, seed: int = 0) -> int:
    """A state-only LeRobot dataset of `frames` frames; returns the number of episodes."""
    from amc_jax.lerobot import DatasetWriter
    from amc_jax.lerobot import EpisodeData

    rng = np.random.default_rng(seed)
    n_ep = 0
    extra = {SYNTH_KEY: _synth_record(frames, episode_len, seed)}
    with DatasetWriter(root, fps=30, image_mode="png", overwrite=True, extra_info=extra) as w:
        left = frames
        while left > 0:
            n = min(episode_len, left)
            w.add_episode(EpisodeData(frames={"observation.state": synthetic_states(n, rng)}, task="sweep"))
            left -= n
            n_ep += 1
    return n_ep


def _synth_record(frames: int, episode_len: int, seed: int) -> dict:
    return {"version": SYNTH_VERSION, "frames": frames, "episode_len": episode_len, "seed": seed}


def ensure_synthetic(root: Path, frames: int, episode_len: int, seed: int = 0) -> tuple[int, float | None]:
    """(episodes, build seconds): the dataset at `root` if it is this synthetic one (same frames, episode length,
    seed; build time None), else built there. A non-empty `root` that is not a bench_fk dataset is refused, never
    replaced."""
    import json

    info = root / "meta" / "info.json"
    rec = None
    if info.is_file():
        try:
            rec = json.loads(info.read_text()).get(SYNTH_KEY)
        except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
            rec = None
        if rec == _synth_record(frames, episode_len, seed) and (root / "meta" / "stats.json").is_file():
            return int(json.loads(info.read_text())["total_episodes"]), None
    if root.is_dir() and any(root.iterdir()) and rec is None:
        raise SystemExit(f"{root} is not empty and holds no bench_fk synthetic dataset: not replacing it")
    t0 = time.perf_counter()
    n_ep = write_synthetic(root, frames, episode_len, seed)
    return n_ep, time.perf_counter() - t0


def e2e(args) -> int:
    import contextlib
    import io
    import shutil
    import tempfile

    from amc_jax.labels import cli

    t_start = time.perf_counter()
    if args.dataset_dir:
        work, root = None, Path(args.dataset_dir)
    else:
        work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench_fk_"))
        root = work / "synthetic"
    n_ep, t_write = ensure_synthetic(root, args.frames, args.episode_len)
    runs = ["cold (compile included)"] + (["warm (same process)"] if args.warm else [])
    parts: dict[str, dict[str, float]] = {r: {} for r in runs}
    totals: dict[str, float] = {}
    cur = [runs[0]]

    def timed(name, fn):
        def wrapper(*a, **k):
            t = time.perf_counter()
            out = fn(*a, **k)
            d = parts[cur[0]]
            d[name] = d.get(name, 0.0) + time.perf_counter() - t
            return out

        return wrapper

    orig = {k: getattr(cli, k) for k in ("read_states", "label_dataset", "write_sidecar")}
    cli.read_states = timed("parquet read (read_states)", orig["read_states"])
    cli.label_dataset = timed("FK + gate (label_dataset)", orig["label_dataset"])
    cli.write_sidecar = timed("sidecar write (write_sidecar)", orig["write_sidecar"])
    argv = ["--dataset", str(root), "--robot", "builtin", "--batch", str(args.label_batch), "--no-progress"]
    try:
        for r in runs:
            cur[0] = r
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                rc = cli.main(argv)
            totals[r] = time.perf_counter() - t0
            if rc != 0:
                raise RuntimeError(f"labels CLI exited {rc}")
            parts[r]["rest of the CLI (fingerprint, limit check, counts, meta)"] = totals[r] - sum(parts[r].values())
    finally:
        for k, f in orig.items():
            setattr(cli, k, f)
    # FK alone over the same horizons and batches (the labeler's FK share; the gate is the rest)
    data = cli.read_states(root)
    robot = Robot.builtin()
    fk = jax.jit(robot.fk)
    b, h = args.label_batch, LabelConfig().horizon
    rows = np.arange(min(b, args.frames))
    x, _ = cli._horizons(data, rows, h)
    x = np.concatenate([x, np.broadcast_to(x[:1], (b - len(rows),) + x.shape[1:])]) if len(rows) < b else x
    qd = jax.device_put(robot.qpos_from_state(x))
    jax.block_until_ready(fk(qd))
    n_batches = -(-args.frames // b)
    t0 = time.perf_counter()
    for _ in range(n_batches):
        jax.block_until_ready(fk(qd))
    fk_s = time.perf_counter() - t0
    dev = jax.devices()[0]
    built = (
        f"dataset build {t_write:.2f} s (not in the figures below)"
        if t_write is not None
        else f"dataset reused from {root} (no build)"
    )
    print(f"\n# python tools/bench_fk.py {' '.join(sys.argv[1:])}")
    print(
        f"# {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} | device {dev.platform}:{dev.device_kind} | jax "
        f"{jax.__version__} | mujoco {mujoco.__version__} | {os.cpu_count()} CPUs\n"
    )
    print(f"{args.frames:,} frames in {n_ep} episodes; label batch {b}; {built}\n")
    print("| part | " + " | ".join(f"{r}: s | frames/s" for r in runs) + " |")
    print("|---|" + "---:|---:|" * len(runs))
    for name in parts[runs[0]]:
        cells = [f"{parts[r][name]:.3f} | {args.frames / max(parts[r][name], 1e-9):,.0f}" for r in runs]
        print(f"| {name} | " + " | ".join(cells) + " |")
    fk_cells = " | ".join(f"{fk_s:.3f} | {args.frames / fk_s:,.0f}" for _ in runs)
    print(f"| of FK + gate: MJX FK alone ({n_batches} batches, compiled) | {fk_cells} |")
    cells = [f"**{totals[r]:.3f}** | {args.frames / totals[r]:,.0f}" for r in runs]
    print("| **labels CLI end to end** | " + " | ".join(cells) + " |")
    print(
        f"\nbench wall {time.perf_counter() - t_start:.1f} s: dataset build "
        f"{t_write or 0.0:.1f} + CLI runs {sum(totals.values()):.1f} + MJX FK alone {fk_s:.1f} + the rest"
    )
    if work is not None and not args.workdir and not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def _has(plat: str) -> bool:
    try:
        return len(jax.devices(plat)) > 0
    except RuntimeError:
        return False


if __name__ == "__main__":
    from amc_jax import entry

    raise SystemExit(entry.run(main, prog="tools/bench_fk.py"))
