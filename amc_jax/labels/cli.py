"""`python -m amc_jax.labels --dataset DIR --robot builtin|SPEC`: FK labels for every frame of a LeRobot dataset.

For each frame t of an episode of T frames, the horizon is the states t .. t + H (H + 1 poses); past the episode
end it repeats the last frame, and `label_horizon` records the valid steps min(H, T - 1 - t). States are read from
`observation.state` ([q_L, g_L, q_R, g_R] for the robot spec), FK'd with MJX and gated (`amc_jax.labels.gate`);
the result is written as a sidecar (`amc_jax.labels.sidecar`) and summarised per arm.

Axis legend: N frames, P = H + 1 poses, D state dim, A arms.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import json
import sys
from pathlib import Path

import numpy as np

import amc_jax._env  # noqa: F401  (sets the MJX-on-CPU XLA flag before jax loads)
from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_NAMES
from amc_jax.atoms import NUM_ATOMS
from amc_jax.config import ConfigError
from amc_jax.config import apply_overrides
from amc_jax.conventions import CONTROL_HZ
from amc_jax.conventions import LABEL_KIND_NAMES
from amc_jax.conventions import LabelKind
from amc_jax.kinematics import Robot
from amc_jax.kinematics import SpecError
from amc_jax.labels.gate import LabelConfig
from amc_jax.labels.labeler import shared_labeler
from amc_jax.labels.sidecar import empty_fields
from amc_jax.labels.sidecar import write_sidecar
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot.fingerprint import FINGERPRINT_KEY
from amc_jax.lerobot.fingerprint import dataset_fingerprint

__all__ = ["DatasetError", "label_dataset", "main", "read_states", "summary_table"]


class DatasetError(ValueError):
    """The dataset cannot be labeled as asked; the message says why."""


@dataclasses.dataclass
class StateData:
    states: np.ndarray  # (N, D) in global frame-index order
    episode_index: np.ndarray  # (N,)
    frame_index: np.ndarray  # (N,)
    index: np.ndarray  # (N,)
    ep_start: np.ndarray  # (N,) global index of the frame's episode start
    ep_stop: np.ndarray  # (N,) exclusive end
    fps: float


def _check_info(root: Path, state_key: str) -> dict:
    if not root.is_dir():
        raise DatasetError(f"dataset directory {str(root)!r} does not exist")
    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        raise DatasetError(f"{root}: not a LeRobot dataset (meta/info.json is missing)")
    try:
        info = json.loads(info_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{info_path}: not valid JSON ({e})") from e
    feats = info.get("features", {})
    if state_key not in feats:
        raise DatasetError(f"{root}: no feature {state_key!r} in meta/info.json; features: {sorted(feats)}")
    if "fps" not in info:
        raise DatasetError(f"{info_path}: required key 'fps' is missing")
    return info


def read_states(root: str | Path, state_key: str = "observation.state") -> StateData:
    """States and episode structure of a LeRobot v3.0 dataset, read with `amc_jax.lerobot.LeRobotDataset`."""
    root = Path(root)
    info = _check_info(root, state_key)
    try:
        ds = LeRobotDataset(root, image_keys=[])
    except (ValueError, KeyError, OSError) as e:
        raise DatasetError(f"{root}: cannot read the dataset: {e}") from e
    states = np.asarray(ds.column(state_key), dtype=np.float32)
    n = len(states)
    ep = np.zeros(n, np.int64)
    fr = np.zeros(n, np.int64)
    for e in range(ds.num_episodes):
        a, b = ds.episode_bounds(e)
        ep[a:b] = e
        fr[a:b] = np.arange(b - a)
    index = np.arange(n)
    if states.ndim != 2:
        raise DatasetError(f"{root}: {state_key!r} must be a vector per frame, got shape {states.shape[1:]}")
    bad = np.flatnonzero(~np.isfinite(states).all(axis=1))
    if len(bad):  # FK of a NaN state labels garbage silently
        f = int(bad[0])
        raise DatasetError(
            f"{root}: {state_key} at episode {int(ep[f])}, frame {int(fr[f])} (global frame {f}) is not finite "
            f"({len(bad)} frames in all)"
        )
    n = len(states)
    change = np.flatnonzero(np.diff(ep) != 0) + 1
    starts = np.concatenate([[0], change])
    stops = np.concatenate([change, [n]])
    ep_start = np.repeat(starts, stops - starts)
    ep_stop = np.repeat(stops, stops - starts)
    return StateData(states, ep, fr, index, ep_start, ep_stop, float(info["fps"]))


JOINT_MARGIN = 0.05  # rad beyond a joint limit still accepted (as `amc_jax.data.validate`)
GRIPPER_MARGIN = 0.05


def check_limits(data: StateData, robot: Robot, root) -> None:
    """Every state within the robot's joint limits (+ JOINT_MARGIN rad; grippers [0, 1] + GRIPPER_MARGIN): FK of a
    state the robot cannot reach labels nonsense, so the first offending frame is named."""
    lo, hi, names = robot.state_limits(JOINT_MARGIN, GRIPPER_MARGIN)
    if len(lo) != data.states.shape[1]:
        return  # the width mismatch is reported by the labeler, naming state_columns
    bad = (data.states < lo) | (data.states > hi)
    rows = np.flatnonzero(bad.any(axis=1))
    if not len(rows):
        return
    f = int(rows[0])
    c = int(np.flatnonzero(bad[f])[0])
    lo0, hi0, _ = robot.state_limits()
    raise DatasetError(
        f"{root}: observation.state at episode {int(data.episode_index[f])}, frame {int(data.frame_index[f])} (global "
        f"frame {f}): column {c} ({names[c]}) = {float(data.states[f, c]):.4g} is outside the robot's limits "
        f"[{lo0[c]:.4g}, {hi0[c]:.4g}] (+{JOINT_MARGIN} rad, grippers "
        f"+{GRIPPER_MARGIN}; {len(rows)} frames in all): is this the robot's spec / model, and are the state columns "
        "in its units (rad, m; gripper 0 closed .. 1 open)?"
    )


def _horizons(data: StateData, rows: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(len(rows), H + 1, D) state horizons (padded with the episode's last frame) and valid step counts."""
    last = data.ep_stop[rows] - 1
    idx = np.minimum(rows[:, None] + np.arange(horizon + 1)[None], last[:, None])
    return data.states[idx], np.minimum(horizon, last - rows).astype(np.int32)


def label_dataset(
    data: StateData, robot: Robot, cfg: LabelConfig, batch: int = 256, progress: bool = True
) -> dict[str, np.ndarray]:
    """Sidecar arrays for every frame. Batches are padded to `batch` rows so one executable serves them all.

    The states go to the device once (N x D floats: 0.2 GB for 3M frames of 16); each batch's horizons are gathered
    there (`_device_horizons`, one compile per batch size and N) rather than built on the host and copied over
    (H + 1 = 51 times the state bytes: host gather and copy were ~95% of this on a GPU, the FK 3%), and batch k's
    labels are fetched (one `device_get`) while batch k + 1 runs. Horizons, padding and labeler call are those of
    `_horizons` + `labeler(x)` on the host, so the labels are too (bit for bit)."""
    import jax
    from tqdm import tqdm

    d = data.states.shape[1]
    if d != robot.spec.state_dim:
        raise DatasetError(
            f"state dim {d} of the dataset does not match the robot spec: {robot.spec.state_dim} state_columns "
            f"({', '.join(f'{a.name} ({a.role}): {a.dof} joints' for a in robot.spec.arms)}; give one state_columns "
            "entry per dataset column, null for a column the robot does not use)"
        )
    labeler = shared_labeler(robot, cfg)
    n = len(data.states)
    out = empty_fields(n)
    arm_slot = [ARMS.index(a) for a in robot.arm_names]
    valid = np.minimum(cfg.horizon, data.ep_stop - 1 - np.arange(n)).astype(np.int32)
    for slot in arm_slot:
        out["label_horizon"][:, slot] = valid
    fields = (
        ("label_kind", "kind"),
        ("label_atoms", "atoms"),
        ("label_weights", "weights"),
        ("displacement", "displacement"),
        ("label_probs", "probs"),
        ("label_active_blocks", "n_active"),
    )
    states = jax.device_put(data.states)
    last = jax.device_put((data.ep_stop - 1).astype(np.int32))
    gather = _device_horizons(batch, cfg.horizon)

    def store(i0: int, m: int, lab) -> None:
        lab = jax.device_get(lab)  # every field in one go
        for k, slot in enumerate(arm_slot):
            for dst, src in fields:
                out[dst][i0 : i0 + m, slot] = getattr(lab, src)[:m, k]
        bar.update(m)

    with tqdm(total=n, unit="frame", desc="FK labels", disable=not progress) as bar:
        pending = None
        for i0 in range(0, n, batch):
            lab = labeler(gather(states, last, np.int32(i0)))  # dispatched: runs while the last batch is stored
            if pending is not None:
                store(*pending)
            pending = (i0, min(batch, n - i0), lab)
        if pending is not None:
            store(*pending)
    out["index"] = data.index.astype(np.int64)
    out["episode_index"] = data.episode_index.astype(np.int64)
    out["frame_index"] = data.frame_index.astype(np.int64)
    return out


@functools.lru_cache(maxsize=8)
def _device_horizons(batch: int, horizon: int):
    """jit (states (N, D), last (N,) episode-end index, i0) -> the (batch, H + 1, D) horizons of rows i0 ..
    i0 + batch - 1, as `_horizons`; rows past N repeat row i0's horizon (the host path's padding by x[:1])."""
    import jax
    import jax.numpy as jnp

    def f(states, last, i0):
        rows = i0 + jnp.arange(batch, dtype=jnp.int32)
        rows = jnp.where(rows < states.shape[0], rows, i0)
        idx = jnp.minimum(rows[:, None] + jnp.arange(horizon + 1, dtype=jnp.int32)[None], last[rows][:, None])
        return states[idx]

    return jax.jit(f)


def counts(arrays: dict[str, np.ndarray], arms=ARMS) -> dict:
    """Per arm: frames per label kind and per atom (single atoms; both atoms of a dual)."""
    res = {}
    for slot, arm in enumerate(ARMS):
        if arm not in arms:
            continue
        kind = arrays["label_kind"][:, slot]
        atoms = arrays["label_atoms"][:, slot]
        per_kind = {LABEL_KIND_NAMES[k]: int((kind == k).sum()) for k in range(len(LABEL_KIND_NAMES))}
        single = np.bincount(atoms[kind == LabelKind.SINGLE, 0], minlength=NUM_ATOMS)
        dual = np.bincount(atoms[kind == LabelKind.DUAL].reshape(-1), minlength=NUM_ATOMS)
        res[arm] = {
            "kinds": per_kind,
            "single_atoms": {ATOM_NAMES[i]: int(single[i]) for i in range(13) if single[i]},
            "dual_atoms": {ATOM_NAMES[i]: int(dual[i]) for i in range(13) if dual[i]},
        }
    return res


def summary_table(stats: dict, n: int) -> str:
    lines = ["| arm | " + " | ".join(LABEL_KIND_NAMES) + " |", "|---|" + "---:|" * len(LABEL_KIND_NAMES)]
    for arm, s in stats.items():
        cells = [f"{s['kinds'][k]} ({100.0 * s['kinds'][k] / max(n, 1):.1f}%)" for k in LABEL_KIND_NAMES]
        lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| arm | " + " | ".join(ATOM_NAMES[:12]) + " |")
    lines.append("|---|" + "---:|" * 12)
    for arm, s in stats.items():
        cells = [f"{s['single_atoms'].get(a, 0)}/{s['dual_atoms'].get(a, 0)}" for a in ATOM_NAMES[:12]]
        lines.append(f"| {arm} (single/dual) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m amc_jax.labels", description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="LeRobot v3.0 dataset directory")
    p.add_argument("--robot", default="builtin", help="'builtin' or a robot spec file (.json / .py)")
    p.add_argument("--model", default=None, help="robot MJCF/URDF (overrides the one the spec names)")
    p.add_argument("--out", default=None, help="sidecar directory (default DATASET/amc_labels)")
    p.add_argument("--state-key", default="observation.state")
    p.add_argument("--batch", type=int, default=256, help="horizons per FK call (one compile per value)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a LabelConfig field")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        robot = Robot.from_spec_arg(args.robot, model=args.model)
        data = read_states(args.dataset, args.state_key)
        cfg = apply_overrides(LabelConfig(), args.set)
        fps_set = any(o.split("=", 1)[0].strip() == "fps" for o in args.set)
        if not fps_set and data.fps != cfg.fps:
            cfg = dataclasses.replace(cfg, fps=data.fps)  # scores are per second: use the dataset's rate
        if data.fps != CONTROL_HZ:
            print(
                f"warning: {args.dataset} records {data.fps:g} fps, not the {CONTROL_HZ} Hz the recipes assume: the "
                f"{cfg.horizon}-step horizon covers {cfg.horizon / data.fps:.2f} s (the gate's speeds are per second "
                f"at {cfg.fps:g} fps; horizons and blocks count frames)",
                file=sys.stderr,
            )
        if args.batch <= 0:
            raise DatasetError(f"--batch must be positive, got {args.batch}")
        check_limits(data, robot, args.dataset)
        arrays = label_dataset(data, robot, cfg, batch=args.batch, progress=not args.no_progress)
    except (DatasetError, SpecError, ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    stats = counts(arrays, robot.arm_names)
    out = Path(args.out) if args.out else Path(args.dataset) / "amc_labels"
    meta = {
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "format": "labels.npz: one row per global frame index; see amc_jax/labels/sidecar.py",
        "config": cfg.to_dict(),
        "robot": {
            "spec": robot.spec.to_dict(),
            "model_sha256": robot.model_hash,
            # absolute paths: the evaluation reads the robot back from here, from whatever working directory
            "arg": args.robot if args.robot == "builtin" else str(Path(args.robot).resolve()),
            "model": str(Path(args.model).resolve()) if args.model else None,
        },
        "dataset": {
            "root": str(Path(args.dataset).resolve()),
            "fps": data.fps,
            "state_key": args.state_key,
            # the labels are refused on any other data (amc_jax.data.loader)
            FINGERPRINT_KEY: dataset_fingerprint(args.dataset),
        },  # fmt: skip
        "counts": stats,
    }
    write_sidecar(out, arrays, meta)
    n = len(arrays["label_kind"])
    print(f"wrote {n} frames of labels to {out}")
    print(summary_table(stats, n))
    for line in no_atomic_motion_warnings(stats, n):
        print(line, file=sys.stderr)
    return 0


def no_atomic_motion_warnings(stats: dict, n: int) -> list[str]:
    """Warnings for data in which the FK labeler found no atomic motion: no single label on any arm, or none at all.

    z_T trains only on rows with an atomic label (single, dual, hold) and the steering protocol intervenes on single
    and dual modes: such data gives those stages little or nothing."""
    single = sum(s["kinds"]["single"] for s in stats.values())
    atomic = sum(s["kinds"][k] for s in stats.values() for k in ("single", "dual", "hold"))
    out = []
    if atomic == 0:
        out.append(
            f"warning: none of the {n} frames has an atomic label (single, dual or hold) on any arm: the data shows "
            "no atomic motion the labeler recognizes, so z_T has no rows to train on (record atomic episodes, or "
            "check --robot / the spec's TCP and the label gate's --set thresholds)"
        )
    elif single == 0:
        out.append(
            f"warning: none of the {n} frames has a single-atom label on any arm ({atomic} dual / hold): the "
            "data shows no single atomic motion, so z_T sees atoms only in pairs (or holds) and the steering "
            "protocol can measure dual modes at most"
        )
    return out
