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
    args = ap.parse_args(argv)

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


def _has(plat: str) -> bool:
    try:
        return len(jax.devices(plat)) > 0
    except RuntimeError:
        return False


if __name__ == "__main__":
    from amc_jax import entry

    raise SystemExit(entry.run(main, prog="tools/bench_fk.py"))
