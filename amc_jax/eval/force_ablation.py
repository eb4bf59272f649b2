"""Force-route ablation (paper Table force-ablation; SPEC section 5).

With every non-force input fixed (images, state, prompt, recorded executed prefix, initial noise), the suffix h >= i
of an RTC update at offset i is regenerated under three force conditions:
  disabled  the route is off: z = z_M;
  shifted   the force-state history of the frame half an episode away (same episode, same offset: RTC phase kept,
            current contact misaligned);
  matched   the example's own history.
Errors against the recorded demonstration over the suffix: joints (rad, the 14 arm joints) and TCP position (mm,
per arm, from FK); RMSE suffix-length weighted (weights 50 - i, `metrics.suffix_weighted_rmse`).

Outputs: force_ablation.md, force_ablation.json, force_ablation.png (per-offset RMSE per condition).

Axis legend: B batch, H horizon, A action width (32), W 120 Hz samples, C channels, arm axis 2 = [right, left].
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.conventions import StateLayout
from amc_jax.data import loader
from amc_jax.data import transforms as tf
from amc_jax.data.norm import unnormalize
from amc_jax.eval import metrics as M
from amc_jax.nn.pi05 import Observation

__all__ = ["CONDITIONS", "ablation_examples", "regenerate", "run_force_ablation", "suffix_errors"]

CONDITIONS = ("disabled", "shifted", "matched")


def regenerate(policy, batch: dict, force: tuple | None, noise) -> np.ndarray:
    """Model-space chunk (B, H, A): suffix regenerated at batch['rtc_offset'], prefix clamped to the recording."""
    p = policy
    obs = Observation.from_batch(batch)
    prefix, z_m = p.encode_fn(p.params, obs)
    off = jnp.asarray(batch["rtc_offset"], jnp.int32)
    z = z_m
    if force is not None:
        slow, fast, valid = (jnp.asarray(x) for x in force)
        z = p.force_fn(p.params, z_m, slow, fast, jnp.asarray(valid, bool), off)
    rec = jnp.asarray(batch["actions"], jnp.float32)
    return np.asarray(p.sample_fn(p.params, prefix, z, noise, rec, off))


def suffix_errors(policy, robot, batch: dict, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(joint errors (B, H, 14) rad, TCP position errors (B, H, 2) mm) of a regenerated chunk vs the recording."""
    raw_state = np.asarray(unnormalize(np.asarray(batch["state"]), policy.stats["state"]))
    pred = policy.to_robot(x, raw_state)
    true = policy.to_robot(np.asarray(batch["actions"]), raw_state)
    s = robot.spec.state_dim
    dims = StateLayout.from_dims(s).arm_joint_dims  # [q_L, q_R], grippers excluded
    joint = pred[..., dims] - true[..., dims]
    b, h = pred.shape[:2]
    pp, _ = robot.fk_numpy(np.asarray(robot.qpos_from_state(pred.reshape(-1, s).astype(np.float64))))
    pt, _ = robot.fk_numpy(np.asarray(robot.qpos_from_state(true.reshape(-1, s).astype(np.float64))))
    tcp = 1000.0 * np.linalg.norm(pp - pt, axis=-1).reshape(b, h, 2)
    return joint, tcp


def run_force_ablation(policy, robot, pairs: Iterable[tuple[dict, dict]], out_dir, *, seed: int = 0) -> dict:
    """pairs: (batch, shifted) with `shifted` holding the half-episode-shifted force windows of the same examples."""
    if hasattr(policy, "require_amc"):  # the ablation switches the AMC force route
        policy.require_amc("the force-route ablation")
    errs = {c: {"joint": [], "tcp": []} for c in CONDITIONS}
    offsets = []
    for k, (batch, shifted) in enumerate(pairs):
        off = np.asarray(batch["rtc_offset"])
        if not np.array_equal(off, np.asarray(shifted["rtc_offset"])):
            raise ValueError("shifted history must use the same RTC offsets as the matched batch")
        noise = jax.random.normal(jax.random.fold_in(jax.random.key(seed), k), np.shape(batch["actions"]))
        forces = {"disabled": None,
                  "shifted": (shifted["wrench_slow"], shifted["wrench_fast"], shifted["fast_valid"]),
                  "matched": (batch["wrench_slow"], batch["wrench_fast"], batch["fast_valid"])}  # fmt: skip
        for c in CONDITIONS:
            j, t = suffix_errors(policy, robot, batch, regenerate(policy, batch, forces[c], noise))
            errs[c]["joint"].append(j)
            errs[c]["tcp"].append(t)
        offsets.append(off)
    if not offsets:
        raise ValueError("force ablation got no examples")
    offsets = np.concatenate(offsets)
    h = policy.horizon
    table, per_offset = [], {}
    for c in CONDITIONS:
        j, t = np.concatenate(errs[c]["joint"]), np.concatenate(errs[c]["tcp"])
        table.append({"condition": c, "joint_rad": M.suffix_weighted_rmse(j, offsets, h),
                      "tcp_mm": M.suffix_weighted_rmse(t, offsets, h)})  # fmt: skip
        per_offset[c] = {int(o): M.suffix_weighted_rmse(j[offsets == o], offsets[offsets == o], h)
                         for o in np.unique(offsets)}  # fmt: skip
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["### Force-route ablation (suffix-length weighted RMSE)", ""]
    lines += ["| Force condition | Joint (rad) | TCP (mm) |", "|---|---:|---:|"]
    lines += [f"| {r['condition']} | {r['joint_rad']:.4f} | {r['tcp_mm']:.2f} |" for r in table]
    lines.append(f"\n{len(offsets)} examples, offsets {sorted(set(offsets.tolist()))}.")
    (out / "force_ablation.md").write_text("\n".join(lines) + "\n")
    res = {"table": table, "per_offset_joint_rad": per_offset, "n": int(len(offsets))}
    (out / "force_ablation.json").write_text(json.dumps(res, indent=1))
    _plot(per_offset, out / "force_ablation.png")
    return res


def _plot(per_offset: dict, path: os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for c, d in per_offset.items():
        ks = sorted(d)
        ax.plot(ks, [d[k] for k in ks], "o-", label=c)
    ax.set_xlabel("RTC offset i")
    ax.set_ylabel("joint RMSE (rad)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------------------- dataset examples
def ablation_examples(data_cfg, stats, tokenizer, *, split="train", num_examples: int = 50, batch_size: int = 8,
                      seed: int = 0, families: tuple[str, ...] | None = ("plug", "vase"), dataset=None):  # fmt: skip
    """(batch, shifted) pairs from a dataset: seeded frames, offsets cycling over the RTC offsets, and the force
    windows of the frame half an episode away (same episode, same offset) for the shifted condition."""

    cfg = data_cfg.replace(families=families) if families is not None else data_cfg
    src = loader.make_source(cfg, split=split, dataset=dataset)
    frames, starts, stops = (np.asarray(getattr(src, k)) for k in ("_frames", "_starts", "_stops"))
    index_of = {int(f): i for i, f in enumerate(frames)}
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(src), size=min(num_examples, len(src)), replace=False)

    def transform(offset):
        return tf.SampleTransform(
            stats=stats, tokenizer=tokenizer, state_dim=src.state_dim, image_size=tuple(cfg.image_size),
            vision=cfg.vision, augment=False, max_token_len=cfg.max_token_len, action_horizon=cfg.action_horizon,
            action_dim=cfg.action_dim, wrench_channels=cfg.wrench_channels, rtc_offsets=cfg.rtc_offsets,
            rtc_offset=offset, normalize_wrench=cfg.normalize_wrench and cfg.wrench_key is not None,
            flow_mask="action_dims",
        )  # fmt: skip

    tfs = {o: transform(o) for o in cfg.rtc_offsets}
    items = []
    for n, i in enumerate(picks):
        o = cfg.rtc_offsets[n % len(cfg.rtc_offsets)]
        f, a, b = int(frames[i]), int(starts[i]), int(stops[i])
        g = a + (f - a + (b - a) // 2) % (b - a)
        j = index_of.get(g, int(i))
        r = np.random.default_rng(0)
        x, y = tfs[o](src[int(i)], r), tfs[o](src[j], r)
        x["frame_index"], y["frame_index"] = np.int64(f), np.int64(frames[j])  # kept for inspection
        items.append((x, y))
    for k in range(0, len(items), batch_size):
        chunk = items[k : k + batch_size]
        yield tuple(loader._stack([c[s] for c in chunk]) for s in (0, 1))
