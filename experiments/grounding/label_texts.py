"""Probe (issue 27, lead 3): which FK single-atom labels does each native subtask text carry, per arm?

z_M is taught on the native subtask text with full observation; its direction d_M is pulled towards the FK label of
each row. A text whose rows carry opposite atoms for one arm (the vase's "rotate" covering the twist +rz and the
unwind -rz, say) leaves the sign to vision alone, and one held-out episode of such a text can decide an arm's score.
This counts, on the training split, the single-atom FK labels per (native subtask text, arm), in rows and in
episodes, and flags the texts where both atoms of an opposite pair each hold at least `--min-share` of the arm's
single rows.

    python experiments/grounding/label_texts.py --dataset DIR [--split train] [--out FILE.json]

Axis legend: N frames, 2 arms [right, left], 13 atoms (`amc_jax.atoms.ATOM_NAMES`).
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_NAMES
from amc_jax.atoms import OPPOSITE
from amc_jax.conventions import LabelKind
from amc_jax.data.labels import load_labels
from amc_jax.data.source import LeRobotSource
from amc_jax.lerobot import LeRobotDataset


def table(dataset: str, split: str = "train", min_share: float = 0.1) -> list[dict]:
    ds = LeRobotDataset(dataset)
    labels = load_labels(dataset, int(ds.num_frames))
    src = LeRobotSource(ds, splits=(split,), with_images=False, wrench_key=None, labels=labels)
    rows: dict = defaultdict(lambda: np.zeros(len(ATOM_NAMES), np.int64))
    episodes: dict = defaultdict(lambda: [set() for _ in ATOM_NAMES])
    for i in range(len(src)):
        f = int(src.frames[i])
        lab = labels.get(f)
        text = src.prompt(i)
        ep = ds.episode_of(f)
        for k, arm in enumerate(ARMS):
            if int(lab["label_kind"][k]) != LabelKind.SINGLE:
                continue
            atom = int(np.argmax(lab["label_weights"][k]))
            rows[(text, arm)][atom] += 1
            episodes[(text, arm)][atom].add(ep)
    out = []
    for (text, arm), counts in sorted(rows.items(), key=lambda kv: (-kv[1].sum(), kv[0])):
        total = int(counts.sum())
        opposite = [
            (ATOM_NAMES[a], ATOM_NAMES[int(OPPOSITE[a])])
            for a in range(len(ATOM_NAMES) - 1)
            if a < OPPOSITE[a] and counts[a] >= min_share * total and counts[OPPOSITE[a]] >= min_share * total
        ]
        out.append({
            "text": text, "arm": arm, "single_rows": total,
            "atoms": {ATOM_NAMES[a]: int(c) for a, c in enumerate(counts) if c},
            "episodes": {ATOM_NAMES[a]: len(e) for a, e in enumerate(episodes[(text, arm)]) if e},
            "opposite_pairs": opposite,
        })  # fmt: skip
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--min-share", type=float, default=0.1)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    res = table(args.dataset, args.split, args.min_share)
    print("| native subtask text | arm | single rows | atoms (rows / episodes) | opposite pair |")
    print("|---|---|---:|---|---|")
    for r in res:
        atoms = ", ".join(f"{a} {n}/{r['episodes'][a]}" for a, n in sorted(r["atoms"].items(), key=lambda x: -x[1]))
        flag = "; ".join(f"{a} vs {b}" for a, b in r["opposite_pairs"]) or "-"
        print(f"| {r['text']} | {r['arm']} | {r['single_rows']} | {atoms} | {flag} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"dataset": args.dataset, "split": args.split, "min_share": args.min_share, "rows": res}, f,
                      indent=1)  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
