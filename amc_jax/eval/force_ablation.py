"""Force-route ablation (paper Table force-ablation; SPEC section 5).

With every non-force input fixed (images, state, prompt, recorded executed prefix, initial noise), the suffix h >= i
of an RTC update at offset i is regenerated under three force conditions:
  disabled  the route is off: z = z_M;
  shifted   the force-state history of the frame half an episode away (same episode, same offset: RTC phase kept,
            current contact misaligned);
  matched   the example's own history.
Errors against the recorded demonstration over the suffix: joints (rad, the 14 arm joints) and TCP position (mm,
per arm, from FK); RMSE suffix-length weighted (weights 50 - i, `metrics.suffix_weighted_rmse`).

Examples (`run_on_dataset`) come from the held-out split's contact episodes (plug, vase), which training never read.
Per example the suffix MSE of each condition is recorded, so the table is rebuilt from the records (`summarize`):
the weighted RMSE per condition, and each pair of conditions compared on the same examples (which one's suffix is
closer to the demonstration: wins / losses, the win share among non-tied examples with its 95% Wilson interval, and
the exact sign test).

Outputs: records.jsonl.gz (one record per example), force_ablation.md, force_ablation.json, force_ablation.png
(per-offset RMSE per condition).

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

from amc_jax.data import loader
from amc_jax.data.norm import unnormalize
from amc_jax.eval import metrics as M
from amc_jax.eval import records as rec_lib
from amc_jax.eval import samples as S
from amc_jax.eval import stats
from amc_jax.eval.budget import describe
from amc_jax.nn.pi05 import Observation

__all__ = ["CONDITIONS", "COMPARISONS", "ablation_examples", "regenerate", "run_force_ablation", "run_on_dataset",
           "suffix_errors", "summarize"]  # fmt: skip

CONDITIONS = ("disabled", "shifted", "matched")
COMPARISONS = (("matched", "shifted"), ("matched", "disabled"), ("shifted", "disabled"))  # (better?, than)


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
    dims = robot.layout.arm_joint_dims  # [q_L, q_R] of the robot's spec, grippers excluded
    joint = pred[..., dims] - true[..., dims]
    b, h = pred.shape[:2]
    pp, _ = robot.fk_numpy(np.asarray(robot.qpos_from_state(pred.reshape(-1, s).astype(np.float64))))
    pt, _ = robot.fk_numpy(np.asarray(robot.qpos_from_state(true.reshape(-1, s).astype(np.float64))))
    tcp = 1000.0 * np.linalg.norm(pp - pt, axis=-1).reshape(b, h, robot.spec.n_arms)
    return joint, tcp


def run_force_ablation(policy, robot, pairs: Iterable[tuple[dict, dict]], out_dir, *, seed: int = 0,
                       meta: dict | None = None, frame_meta: dict | None = None,
                       header: dict | None = None) -> dict:  # fmt: skip
    """pairs: (batch, shifted) with `shifted` holding the half-episode-shifted force windows of the same examples.

    meta: the policy (checkpoint, route, budget) for the records header; frame_meta: {dataset frame: {"episode",
    "family"}} copied into the records; header: extra header fields (split, counts)."""
    if hasattr(policy, "require_amc"):  # the ablation switches the AMC force route
        policy.require_amc("the force-route ablation")
    h = policy.horizon
    recs = []
    for k, (batch, shifted) in enumerate(pairs):
        off = np.asarray(batch["rtc_offset"])
        if not np.array_equal(off, np.asarray(shifted["rtc_offset"])):
            raise ValueError("shifted history must use the same RTC offsets as the matched batch")
        noise = jax.random.normal(jax.random.fold_in(jax.random.key(seed), k), np.shape(batch["actions"]))
        forces = {"disabled": None,
                  "shifted": (shifted["wrench_slow"], shifted["wrench_fast"], shifted["fast_valid"]),
                  "matched": (batch["wrench_slow"], batch["wrench_fast"], batch["fast_valid"])}  # fmt: skip
        mse = {}
        for c in CONDITIONS:
            j, t = suffix_errors(policy, robot, batch, regenerate(policy, batch, forces[c], noise))
            mse[c] = (M.suffix_mse(j, off, h), M.suffix_mse(t, off, h))
        frames = np.asarray(batch.get("frame_index", np.full(len(off), -1)))
        for i, o in enumerate(off):
            f = int(frames[i])
            recs.append({"example": len(recs), "frame": f, **((frame_meta or {}).get(f, {})), "offset": int(o),
                         "weight": int(h - o), "joint_mse": {c: float(mse[c][0][i]) for c in CONDITIONS},
                         "tcp_mse": {c: float(mse[c][1][i]) for c in CONDITIONS}})  # fmt: skip
    if not recs:
        raise ValueError("force ablation got no examples")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rec_lib.write_records(out, "force", {**(header or {}), "horizon": h, "policy": dict(meta or {})}, recs)
    head, recs = rec_lib.read_records(out, "force")
    res = summarize(head, recs)
    (out / "force_ablation.md").write_text(markdown(res, head))
    (out / "force_ablation.json").write_text(json.dumps(res, indent=1))
    _plot(res["per_offset_joint_rad"], out / "force_ablation.png")
    return res


def summarize(header: dict, records: list[dict]) -> dict:
    """From the records alone: per condition the suffix-length weighted RMSE (joint rad, TCP mm), per offset the
    joint RMSE, and per pair of conditions the paired comparison on the same examples (joint and TCP)."""
    h = int(header["horizon"])
    offs = np.array([r["offset"] for r in records])
    joint = {c: np.array([r["joint_mse"][c] for r in records]) for c in CONDITIONS}
    tcp = {c: np.array([r["tcp_mse"][c] for r in records]) for c in CONDITIONS}
    table = [{"condition": c, "joint_rad": M.weighted_rmse(joint[c], offs, h),
              "tcp_mm": M.weighted_rmse(tcp[c], offs, h)} for c in CONDITIONS]  # fmt: skip
    per_offset = {c: {int(o): M.weighted_rmse(joint[c][offs == o], offs[offs == o], h) for o in np.unique(offs)}
                  for c in CONDITIONS}  # fmt: skip
    paired = []
    for a, b in COMPARISONS:
        row = {"better": a, "than": b}
        for name, m in (("joint", joint), ("tcp", tcp)):
            st = stats.sign_test(m[b], m[a])  # a "wins" an example when its error is lower
            lo, hi = stats.wilson_interval(st["wins"], st["wins"] + st["losses"])
            row[name] = {**st, "win_share": st["wins"] / max(st["wins"] + st["losses"], 1), "win_share_ci": [lo, hi]}
        paired.append(row)
    episodes = {r.get("episode") for r in records}
    return {"table": table, "per_offset_joint_rad": per_offset, "paired": paired, "n": int(len(records)),
            "episodes": len(episodes - {None}) or None}  # fmt: skip


def markdown(res: dict, header: dict | None = None, paper: dict | None = None) -> str:
    """The ablation's tables; paper: {condition: (joint rad, TCP mm)} printed in parentheses beside ours."""
    header = header or {}

    def ref(c, i):
        return f" ({paper[c][i]})" if paper and c in paper else ""

    lines = ["### Force-route ablation (suffix-length weighted RMSE)", ""]
    lines += ["| Force condition | Joint (rad) | TCP (mm) |", "|---|---:|---:|"]
    lines += [f"| {r['condition']} | {r['joint_rad']:.4f}{ref(r['condition'], 0)} | {r['tcp_mm']:.2f}"
              f"{ref(r['condition'], 1)} |" for r in res["table"]]  # fmt: skip
    lines += ["", "| Comparison | joint: wins / losses / ties | win share [95% CI] | p | TCP: wins / losses / ties | "
              "win share [95% CI] | p |", "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in res["paired"]:
        cells = []
        for name in ("joint", "tcp"):
            x = r[name]
            lo, hi = x["win_share_ci"]
            ci = "-" if x["wins"] + x["losses"] == 0 else f"{100 * x['win_share']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"
            cells.append(f"{x['wins']} / {x['losses']} / {x['ties']} | {ci} | {x['p']:.3g}")
        lines.append(f"| {r['better']} vs {r['than']} | " + " | ".join(cells) + " |")
    offs = sorted(res["per_offset_joint_rad"][CONDITIONS[0]])
    src = f" from split `{header['split']}`" if header.get("split") else ""
    eps = f" of {res['episodes']} episodes" if res.get("episodes") else ""
    lines.append(f"\n{res['n']} examples{src}{eps}, offsets {offs}. A condition wins an example when its suffix "
                 "error is lower; p: exact sign test on the same examples.")  # fmt: skip
    if header.get("policy"):
        lines.append(f"Training budget (updates / samples): {describe(header['policy'].get('budget'))}.")
    return "\n".join(lines) + "\n"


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
                      seed: int = 0, families: tuple[str, ...] | None = ("plug", "vase"), dataset=None,
                      source=None):  # fmt: skip
    """(batch, shifted) pairs from a dataset: seeded frames, offsets cycling over the RTC offsets, and the force
    windows of the frame half an episode away (same episode, same offset) for the shifted condition.

    source: an opened split source (`amc_jax.eval.samples.open_source`) instead of (split, families, dataset)."""
    cfg = data_cfg.replace(families=families) if families is not None else data_cfg
    src = source if source is not None else loader.make_source(cfg, split=split, dataset=dataset)
    frames, starts, stops = (np.asarray(getattr(src, k)) for k in ("_frames", "_starts", "_stops"))
    index_of = {int(f): i for i, f in enumerate(frames)}
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(src), size=min(num_examples, len(src)), replace=False)
    tfs = {o: S.sample_transform(cfg, src, stats, tokenizer, o, flow_mask="action_dims") for o in cfg.rtc_offsets}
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


def run_on_dataset(policy, robot, data_cfg, out_dir, *, split: str = "heldout", num_examples: int = 50,
                   families: tuple[str, ...] = ("plug", "vase"), seed: int = 0, meta: dict | None = None,
                   dataset=None) -> dict:  # fmt: skip
    """The ablation on `num_examples` frames of the split's contact episodes (default: held out from training)."""
    src = S.open_source(data_cfg, split, families=families, dataset=dataset)
    frames, eps, fams = S.frame_info(src)
    info = {int(f): {"episode": int(e), "family": str(m)} for f, e, m in zip(frames, eps, fams)}
    pairs = ablation_examples(data_cfg, policy.stats, policy.tokenizer, num_examples=num_examples, seed=seed,
                              families=families, source=src)  # fmt: skip
    header = {"split": split, "families": list(families), "split_episodes": len(src.episodes)}
    return run_force_ablation(policy, robot, pairs, out_dir, seed=seed, meta=meta, frame_meta=info, header=header)
