"""Imitation check: does a policy reproduce its demonstrations on training frames? (issue 16, item 0)

For anchor frames of the training split, the policy samples a chunk with the frame's own training prompt and the
protocol noise `state_noise(seed, frame)` (the steering protocol's, so runs compare); the chunk and the recorded
demonstration are mapped to TCP paths by MuJoCo FK (float64, C API) and compared:

  TCP step      mean ||p_{h+1} - p_h|| per 33 ms step of the path [TCP(state_f), TCP(a_0), ..., TCP(a_{H-1})], over
                the arms the demonstration moves (path length >= `moving_mm`); predicted and demonstrated
  TCP RMS       sqrt(mean_h ||p_pred,h - p_demo,h||^2) over both arms and the unpadded steps
  noise corr    Pearson correlation between the sampled chunk and its initial flow noise in model space, pooled over
                the arm-joint channels and unpadded steps of all frames; a policy that imitates leaves ~0 (the chunk is
                a function of the observation), an undertrained one passes the noise through (0.7-0.9 on main)

The pure functions below take arrays; `evaluate` drives an `InferencePolicy` over a `LeRobotSource`.

Axis legend: N frames, H horizon (50), A model action width (32), S state dims (16), arm axis 2 = [right, left].
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from jaxtyping import Bool
from jaxtyping import Float

from amc_jax.conventions import StateLayout
from amc_jax.data import chunks
from amc_jax.eval.steering import state_noise
from amc_jax.kinematics import Robot

__all__ = [
    "ImitationConfig",
    "demonstration",
    "evaluate",
    "format_summary",
    "noise_correlation",
    "run_on_source",
    "select_frames",
    "summarize",
    "tcp_paths",
    "tcp_rms",
    "tcp_steps",
    "write_outputs",
]


@dataclasses.dataclass(frozen=True)
class ImitationConfig:
    frames_per_episode: int = 4  # anchor frames per episode, evenly spaced over its first len - H frames
    max_episodes: int | None = 8  # evenly spaced over the split's episodes (None: all)
    seed: int = 0  # protocol noise seed (`state_noise(seed, frame)`)
    moving_mm: float = 10.0  # an arm "moves" when its demonstrated TCP path over the chunk is at least this long
    batch: int = 8  # frames per policy call

    def __post_init__(self):
        if self.frames_per_episode < 1:
            raise ValueError(f"frames_per_episode must be >= 1, got {self.frames_per_episode}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1 or None, got {self.max_episodes}")
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")


# ------------------------------------------------------------------------------------------- pure metrics
def tcp_paths(robot, start_state: Float[np.ndarray, "N S"], chunks16: Float[np.ndarray, "N H S"]) -> np.ndarray:
    """TCP positions (N, H + 1, 2, 3) in metres: index 0 the start state's TCP, index h + 1 the TCP of target a_h."""
    start_state, chunks16 = np.asarray(start_state, np.float64), np.asarray(chunks16, np.float64)
    if chunks16.ndim != 3 or start_state.shape != (chunks16.shape[0], chunks16.shape[2]):
        raise ValueError(f"need start states (N, S) and chunks (N, H, S), got {start_state.shape}, {chunks16.shape}")
    n, h, s = chunks16.shape
    states = np.concatenate([start_state[:, None], chunks16], axis=1).reshape(-1, s)
    pos, _ = robot.fk_numpy(np.asarray(robot.qpos_from_state(states)))
    return pos.reshape(n, h + 1, *pos.shape[1:])


def tcp_steps(paths: Float[np.ndarray, "N P 2 3"], valid: Bool[np.ndarray, "N H"]) -> np.ndarray:
    """Mean step length per arm (N, 2) over the valid steps (step h -> h + 1 counts when target h is unpadded)."""
    step = np.linalg.norm(np.diff(paths, axis=1), axis=-1)  # (N, H, 2)
    w = np.asarray(valid, np.float64)[..., None]
    return np.sum(step * w, axis=1) / np.maximum(np.sum(w, axis=1), 1.0)


def tcp_rms(pred: Float[np.ndarray, "N P 2 3"], demo: Float[np.ndarray, "N P 2 3"], valid: Bool[np.ndarray, "N H"]):
    """RMS TCP distance (N, 2) per arm over the valid targets (the shared start, index 0, is left out)."""
    if pred.shape != demo.shape:
        raise ValueError(f"predicted paths {pred.shape} and demonstrated paths {demo.shape} differ in shape")
    d2 = np.sum((pred[:, 1:] - demo[:, 1:]) ** 2, axis=-1)  # (N, H, 2)
    w = np.asarray(valid, np.float64)[..., None]
    return np.sqrt(np.sum(d2 * w, axis=1) / np.maximum(np.sum(w, axis=1), 1.0))


def noise_correlation(
    chunk: Float[np.ndarray, "N H A"], noise: Float[np.ndarray, "N H A"], channels, valid: Bool[np.ndarray, "N H"]
) -> float:
    """Pearson r between model-space chunks and their initial noise, pooled over `channels` and the valid steps."""
    chunk, noise = np.asarray(chunk, np.float64), np.asarray(noise, np.float64)
    if chunk.shape != noise.shape:
        raise ValueError(f"chunk {chunk.shape} and noise {noise.shape} differ in shape")
    m = np.broadcast_to(np.asarray(valid, bool)[..., None], chunk.shape)[..., np.asarray(channels)]
    x, y = chunk[..., channels][m], noise[..., channels][m]
    if x.size < 2 or np.std(x) == 0 or np.std(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def summarize(records: dict, moving_mm: float = 10.0) -> dict:
    """Means over frames (and over the moving arms, for the step) of the per-frame arrays of `evaluate`, in mm."""
    demo_path = records["demo_path_mm"]  # (N, 2)
    moving = demo_path >= moving_mm
    pick = moving if moving.any() else np.ones_like(moving)
    return {
        "frames": int(demo_path.shape[0]),
        "moving_arms": int(moving.sum()),
        "tcp_step_pred_mm": float(records["step_pred_mm"][pick].mean()),
        "tcp_step_demo_mm": float(records["step_demo_mm"][pick].mean()),
        "tcp_rms_mm": float(np.sqrt(np.mean(records["rms_mm"] ** 2))),
        "tcp_rms_moving_mm": float(np.sqrt(np.mean(records["rms_mm"][pick] ** 2))),
        "noise_corr": float(records["noise_corr"]),
    }


def format_summary(s: dict, label: str = "imitation") -> str:
    """One line: TCP step per 33 ms (predicted / demonstration), TCP RMS, chunk-to-noise correlation."""
    ratio = s["tcp_step_pred_mm"] / max(s["tcp_step_demo_mm"], 1e-9)
    return (
        f"{label} on {s['frames']} training frames: TCP step per 33 ms {s['tcp_step_pred_mm']:.1f} mm predicted / "
        f"{s['tcp_step_demo_mm']:.1f} mm demonstration ({ratio:.1f}x, {s['moving_arms']} moving arms); TCP RMS to the "
        f"demonstration {s['tcp_rms_mm']:.1f} mm (moving arms {s['tcp_rms_moving_mm']:.1f} mm); "
        f"corr(chunk, noise) {s['noise_corr']:.2f}"
    )


# ------------------------------------------------------------------------------------------- dataset side
def select_frames(source, cfg: ImitationConfig = ImitationConfig(), horizon: int = 50) -> np.ndarray:
    """Source indices: `frames_per_episode` anchors per episode, evenly spaced where a full chunk exists."""
    eps = np.asarray(source.episodes)
    if cfg.max_episodes is not None and len(eps) > cfg.max_episodes:
        eps = eps[np.round(np.linspace(0, len(eps) - 1, cfg.max_episodes)).astype(int)]
    frames = np.asarray(source.frames)
    out = []
    for ep in eps:
        a, b = (int(v) for v in source.dataset.episode_bounds(int(ep)))
        last = max(b - horizon, a)  # anchors with a full chunk when the episode is long enough
        anchors = np.unique(np.round(np.linspace(a, last, cfg.frames_per_episode)).astype(int))
        anchors = anchors[np.isin(anchors, frames)]
        out.extend(int(np.searchsorted(frames, f)) for f in anchors)
    return np.asarray(out, int)


def demonstration(sample: dict, delta_mask: np.ndarray | None, state_dim: int = 16):
    """(start state (S,), absolute joint targets (H, S), valid (H,)) of one raw source sample."""
    state = np.asarray(sample["state"], np.float32)[:state_dim]
    acts = np.asarray(sample["actions"], np.float32)[:, :state_dim]
    if delta_mask is not None:
        acts = chunks.to_absolute(acts, state, delta_mask)
    return state, acts, ~np.asarray(sample["action_is_pad"], bool)


def evaluate(
    policy, source, indices: Sequence[int] | np.ndarray, robot, cfg: ImitationConfig = ImitationConfig()
) -> dict:
    """Sample the policy on source samples `indices` with their training prompts; per-frame records + summary.

    `policy` is an `InferencePolicy` whose action mode matches the source's; the force route sees a zero history.
    """
    if policy.cfg.action_mode != source.action_mode:
        raise ValueError(f"policy action mode {policy.cfg.action_mode!r} != the source's {source.action_mode!r}")
    sd = policy.cfg.state_dim
    layout = getattr(policy, "layout", None) or StateLayout(sd)  # the robot's layout (from the checkpoint's stats)
    joints = np.flatnonzero(layout.delta_mask())
    starts, demos, preds, valids, model, noises, frames = [], [], [], [], [], [], []
    indices = [int(i) for i in indices]
    for k in range(0, len(indices), cfg.batch):
        part = [source[i] for i in indices[k : k + cfg.batch]]
        obs = [{"state": s["state"][:sd], "images": s["image"]} for s in part]
        fr = [int(s["frame_index"]) for s in part]
        noise = np.stack([state_noise(cfg.seed, f, (policy.horizon, policy.action_dim)) for f in fr])
        out, x = policy.infer_batch(obs, [str(s["prompt"]) for s in part], noise=noise, return_model_space=True)
        for s, o in zip(part, out):
            st, demo, valid = demonstration(s, source.delta_mask, sd)
            starts.append(st), demos.append(demo), preds.append(o[:, :sd]), valids.append(valid)
        model.append(x), noises.append(noise), frames.extend(fr)
    starts, valids = np.stack(starts), np.stack(valids)
    p_demo, p_pred = tcp_paths(robot, starts, np.stack(demos)), tcp_paths(robot, starts, np.stack(preds))
    path_len = np.sum(np.linalg.norm(np.diff(p_demo, axis=1), axis=-1) * valids[..., None], axis=1)
    records = {
        "frames": np.asarray(frames),
        "step_pred_mm": 1e3 * tcp_steps(p_pred, valids),
        "step_demo_mm": 1e3 * tcp_steps(p_demo, valids),
        "rms_mm": 1e3 * tcp_rms(p_pred, p_demo, valids),
        "demo_path_mm": 1e3 * path_len,
        "noise_corr": noise_correlation(np.concatenate(model), np.concatenate(noises), joints, valids),
    }
    return {"records": records, "summary": summarize(records, cfg.moving_mm)}


def run_on_source(policy, source, robot=None, cfg: ImitationConfig = ImitationConfig()) -> dict:
    """`evaluate` on the frames `select_frames` picks (the built-in robot unless one is given)."""
    return evaluate(policy, source, select_frames(source, cfg, policy.horizon), robot or Robot.builtin(), cfg)


def write_outputs(result: dict, out_dir: str | os.PathLike, cfg: ImitationConfig | None = None) -> Path:
    """imitation.md (the summary line and a per-frame table) and imitation.json; returns the markdown path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r, s = result["records"], result["summary"]
    head = "| frame | TCP step pred R / L (mm) | TCP step demo R / L (mm) | TCP RMS R / L (mm) |"
    lines = [format_summary(s), "", head, "|---:|---:|---:|---:|"]
    for i, f in enumerate(r["frames"]):
        sp, sd, rm = r["step_pred_mm"][i], r["step_demo_mm"][i], r["rms_mm"][i]
        lines.append(
            f"| {int(f)} | {sp[0]:.1f} / {sp[1]:.1f} | {sd[0]:.1f} / {sd[1]:.1f} | {rm[0]:.1f} / {rm[1]:.1f} |"
        )
    (out / "imitation.md").write_text("\n".join(lines) + "\n")
    payload = {"config": dataclasses.asdict(cfg) if cfg else None, "summary": s,
               "records": {k: np.asarray(v).tolist() for k, v in r.items()}}  # fmt: skip
    (out / "imitation.json").write_text(json.dumps(payload, indent=1))
    return out / "imitation.md"
