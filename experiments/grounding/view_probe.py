"""Probe (issue 27, leads 1 and 6): is z_M's miss a change of view, and what pulls on the direction heads?

Lead 1. The grounding diagnostic scores z_T in its own view (the row's atomic *label* prompt, no images) and z_M in
its view (the *native* subtask prompt, full observation), so a z_M miss may be the view, not the parameters. This
scores the final z_T and z_M checkpoints of one quickstart workdir in all four views {label, native prompt} x
{images off, on} on the same held-out rows: single-atom nearest-code accuracy and angle per arm, by episode family
(atomic / task episodes, intervals counted in rows and in episodes) and by atom (what a missed atom is read as).

Lead 6. z_M's objective pulls d_M two ways: the flow loss (through the expert's cross-attention to z_M) and the
teacher term (cosine to the frozen z_T direction on the label prompt, weight `loss.w_teacher`). On training batches
(z_M's own pipeline with its teacher table, no augmentation, base phase) this takes both gradients apart (the loss is
linear in the weight: g_teacher = g(w_teacher=1) - g(w_teacher=0), the same noise and flow time) and reports their
norms on the direction heads (amc/dir_*), the rest of the AMC module and the backbone, with the cosine between them.

    python experiments/grounding/view_probe.py --workdir runs/quickstart --out experiments/grounding/results/views

Writes OUT/views.jsonl (one record per checkpoint x view), OUT/gradients.jsonl and OUT/views.md.

Axis legend: N rows, Z latent width, M atoms (13), arm axis 2 = [right, left].
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import amc_jax._env  # noqa: F401  (the CPU XLA flag before jax)

# isort: split
import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.data import make_dataset
from amc_jax.eval import grounding as G
from amc_jax.eval.checkpoint import load_checkpoint
from amc_jax.eval.latent import codebooks
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import episode_family
from amc_jax.nn.routes import build_model
from amc_jax.training import teacher as T
from amc_jax.training.losses.config import Phase
from amc_jax.training.losses.zm import zm_loss
from amc_jax.training.model_view import LinenPolicy

VIEWS = {  # name: (prompt source, vision)
    "label, no images (z_T's view)": ("label", False),
    "label, images": ("label", True),
    "native, no images": ("subtask", False),
    "native, images (z_M's view)": ("subtask", True),
}
BATCH = 16
GROUPS = {  # gradient groups: name -> predicate on the '/'-joined parameter path
    "direction heads (amc/dir_*)": lambda s: s.startswith("amc/dir_"),
    "rest of amc/ (queries, arm MLP, detail; no codebook)": lambda s: (
        s.startswith("amc/") and not s.startswith("amc/dir_") and s != "amc/codebook"
    ),  # fmt: skip
    "backbone (PaliGemma/)": lambda s: s.startswith("PaliGemma/"),
}


def _view_config(data, prompt: str, vision: bool):
    """The grounding diagnostic's view (atomic-label rows, no augmentation) with this prompt source and vision."""
    return G.view_data_config(data, "zt").replace(prompt_source=prompt, vision=vision)


def score_views(stage_dir: Path, data_dir: Path, dataset: LeRobotDataset, split: str = "heldout",
                max_rows: int | None = None) -> list[dict]:  # fmt: skip
    ckpt = load_checkpoint(stage_dir, dataset=str(data_dir))
    model, _, _ = build_model(ckpt.config)
    policy = LinenPolicy(model)
    cb = np.asarray(codebooks(ckpt.params))
    out = []
    for name, (prompt, vision) in VIEWS.items():
        t0 = time.time()
        dcfg = _view_config(ckpt.config.data, prompt, vision)
        # shuffled (fixed seed) so that a row cap samples every episode of the split, not the first few
        batches = make_dataset(dcfg, split=split, train=False, num_epochs=1, global_batch=BATCH, seed=1234)
        d = G.directions(policy, ckpt.params, batches, vision=vision, max_rows=max_rows)
        eps = np.array([dataset.episode_of(int(f)) for f in d["frame_index"]])
        fams = np.array([episode_family(dataset.episode_meta(int(e)), int(e)) for e in eps])
        fam_kind = np.where(fams == "atomic", "atomic episodes", "task episodes")
        rec = {
            "checkpoint": stage_dir.name, "split": split, "view": name, "prompt": prompt, "vision": vision,
            "report": G.grounding_report(d["d"], d["label_kind"], d["label_weights"], cb),
            "by_kind": G.by_family(d["d"], d["label_kind"], d["label_weights"], cb, eps, fam_kind),
            "by_family": G.by_family(d["d"], d["label_kind"], d["label_weights"], cb, eps, fams),
            "per_atom": G.per_atom(d["d"], d["label_kind"], d["label_weights"], cb, eps),
            "seconds": round(time.time() - t0, 1),
        }  # fmt: skip
        out.append(rec)
        print(f"[views] {stage_dir.name} | {split} | {name}: {G.summary_line(rec['report'], 'nearest code', split)} "
              f"({rec['seconds']} s)", flush=True)  # fmt: skip
    return out


def _group_norms(grads) -> dict:
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    out = {}
    for gname, pred in GROUPS.items():
        leaves = [v for k, v in flat if pred("/".join(str(getattr(x, "key", x)) for x in k))]
        out[gname] = leaves
    return out


def gradient_split(zm_dir: Path, data_dir: Path, steps: list[int | None], batches: int = 4) -> list[dict]:
    """Norms of the flow and teacher gradients of z_M's base objective per parameter group, at each z_M step."""
    ckpt0 = load_checkpoint(zm_dir, dataset=str(data_dir))
    cfg = ckpt0.config
    model, _, _ = build_model(cfg)
    policy = LinenPolicy(model)
    table = T.TeacherTable.load(zm_dir / T.FILENAME)
    data = cfg.data.replace(augment=False, prompt_dropout=0.0)
    it = iter(make_dataset(data, split="train", seed=1234, global_batch=BATCH, train=False))
    fixed = [T.attach(table)(next(it)) for _ in range(batches)]
    only_flow = dataclasses.replace(cfg.loss, w_teacher=0.0, w_top5=0.0, w_cone=0.0)
    unit_teacher = dataclasses.replace(only_flow, w_teacher=1.0)

    def grads(loss_cfg):
        return jax.jit(jax.grad(lambda p, b, r: zm_loss(policy, p, b, r, loss_cfg, Phase())[0]))

    g_flow_fn, g_both_fn = grads(only_flow), grads(unit_teacher)
    out = []
    for step in steps:
        if step == 0:  # z_M's start: the z_T checkpoint it was initialized from
            params = load_checkpoint(zm_dir.parent / "zt", dataset=str(data_dir)).params
        else:
            params = load_checkpoint(zm_dir, dataset=str(data_dir), step=step).params
        acc = {g: {"flow": [], "teacher": [], "cos": []} for g in GROUPS}
        for i, b in enumerate(fixed):
            rng = jax.random.key(1000 + i)
            gf = _group_norms(g_flow_fn(params, b, rng))
            gb = _group_norms(g_both_fn(params, b, rng))
            for g in GROUPS:
                vf = jnp.concatenate([x.ravel() for x in gf[g]])
                vt = cfg.loss.w_teacher * (jnp.concatenate([x.ravel() for x in gb[g]]) - vf)
                nf, nt = float(jnp.linalg.norm(vf)), float(jnp.linalg.norm(vt))
                acc[g]["flow"].append(nf)
                acc[g]["teacher"].append(nt)
                acc[g]["cos"].append(float(jnp.vdot(vf, vt) / max(nf * nt, 1e-30)))
        rec = {"step": step if step is not None else "final", "w_teacher": cfg.loss.w_teacher, "batches": batches,
               "batch_size": BATCH, "groups": {}}  # fmt: skip
        for g, a in acc.items():
            f, t = np.median(a["flow"]), np.median(a["teacher"])
            rec["groups"][g] = {"flow_norm": float(f), "teacher_norm": float(t), "ratio": float(f / max(t, 1e-30)),
                                "cos": float(np.median(a["cos"]))}  # fmt: skip
            print(f"[gradients] zm step {rec['step']} | {g}: flow {f:.3g}, w_teacher x teacher {t:.3g}, "
                  f"ratio {f / max(t, 1e-30):.2f}, cos {np.median(a['cos']):+.2f}", flush=True)  # fmt: skip
        out.append(rec)
    return out


def _pct(acc, ci):
    return f"{100 * acc:.0f}% [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"


def markdown(views: list[dict], grads: list[dict]) -> str:
    lines = ["| split | checkpoint | view | right single | left single | right angle | left angle | "
             "right: atomic / task episodes | left: atomic / task episodes |",
             "|---|---|---|---|---|---:|---:|---|---|"]  # fmt: skip
    for r in views:
        rep, fam = r["report"], r["by_kind"]
        cells = []
        for arm in ARMS:
            f = fam[arm]
            parts = [f"{100 * f[k]['acc']:.0f}% of {f[k]['n']} rows / {f[k]['episodes']} ep "
                     f"[{100 * f[k]['ci_episodes'][0]:.0f}, {100 * f[k]['ci_episodes'][1]:.0f}]"
                     for k in ("atomic episodes", "task episodes") if k in f]  # fmt: skip
            cells.append("; ".join(parts))
        acc = [_pct(rep[arm]["single_acc"], rep[arm]["single_acc_ci"]) for arm in ARMS]
        lines.append(f"| {r['split']} | {r['checkpoint']} | {r['view']} | {acc[0]} | {acc[1]} | "
                     f"{rep['right']['single_angle_deg']:.0f} | {rep['left']['single_angle_deg']:.0f} | {cells[0]} | "
                     f"{cells[1]} |")  # fmt: skip
    lines += ["", "By atom (task-episode atoms are the ones that miss):", ""]
    for r in views:
        lines.append(f"- {r['split']}, {r['checkpoint']}, {r['view']}:")
        lines += [f"  - {line}" for line in G.per_atom_lines(r["per_atom"])]
    if grads:
        lines += ["", "| z_M step | group | flow grad norm | w_teacher x teacher grad norm | flow / teacher | cos |",
                  "|---|---|---:|---:|---:|---:|"]  # fmt: skip
        for rec in grads:
            for g, v in rec["groups"].items():
                lines.append(f"| {rec['step']} | {g} | {v['flow_norm']:.3g} | {v['teacher_norm']:.3g} | "
                             f"{v['ratio']:.2f} | {v['cos']:+.2f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", required=True, help="a quickstart workdir (data/, zt/, zm/)")
    p.add_argument("--out", required=True)
    p.add_argument("--splits", default="heldout,train", help="comma-separated splits to score (train: a sample)")
    p.add_argument("--max-rows", type=int, default=1024, help="rows scored on a split other than heldout")
    p.add_argument("--no-gradients", action="store_true")
    p.add_argument("--grad-batches", type=int, default=4)
    a = p.parse_args(argv)
    w, out = Path(a.workdir), Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    data_dir = w / "data"
    dataset = LeRobotDataset(str(data_dir))
    views = [
        r
        for split in a.splits.split(",")
        for stage in ("zt", "zm")
        for r in score_views(w / stage, data_dir, dataset, split, a.max_rows if split != "heldout" else None)
    ]
    (out / "views.jsonl").write_text("".join(json.dumps(r) + "\n" for r in views))
    grads = [] if a.no_gradients else gradient_split(w / "zm", data_dir, [0, None], a.grad_batches)
    if grads:
        (out / "gradients.jsonl").write_text("".join(json.dumps(r) + "\n" for r in grads))
    (out / "views.md").write_text(markdown(views, grads))
    print(f"[views] wrote {out}/views.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
