"""Probe (issue 27): how much of a task episode's phase does one observation carry, read by brute force?

z_M's d_M misses task-episode rows where one native subtask text covers a moving phase and a holding one (the
right arm's "-z" read as hold in the fruit episodes, the left arm's "+rz" in the vase ones): it must tell the phase
from the observation. This asks what a non-parametric reader can tell from the same inputs, with no training
dynamics in the way: each held-out single-atom row of a task episode is given the code (its atom, or hold) of the
majority of its k nearest training rows under the same text key, on one feature set at a time. Two text keys:

  text             the native subtask text itself, as the policy reads it
  template         the text with its object and box-colour words blanked ("place the <fruit> in the <colour> box"):
                   the fruit episodes' texts name objects a held-out episode may pair differently (its text then
                   occurs in training with the other arm, or not at all), and which arm places is in the state

Feature sets:

  state            the robot state of the frame (z-scored on the training rows): what the tiny z_M reads, as digits
  state + images   plus the three cameras at the tiny model's 32 pixels (block means of the stored frames, PCA)
  images           the cameras alone
  state + motion   plus the state's change over the last `--lag` frames: history, which one pi0.5 frame lacks
  state + time     plus the frames since the subtask began: timing, which no observation holds

Training rows are the training split's rows whose arm label is single or hold (the codes nearest-code accuracy can
name); held-out rows are scored as the latent protocol scores d_M. With `--latent NAME=RECORDS` (repeatable: the
latent protocol's records of a z_M on the same dataset) each policy's own hits on the same rows are counted beside
each reader, with the exact McNemar test of reader against policy (rows of one episode are not independent: the
episode counts are given too).

    python experiments/grounding/phase_probe.py --dataset W/data [--latent s0=W/latent/records.jsonl.gz ...] --out DIR

Writes DIR/phase_probe.json (every cell), DIR/rows.jsonl.gz (each cell's rows: frame, episode, labelled code, code
read) and DIR/phase_probe.md. Axis legend: N rows, F features, 2 arms.
"""

from __future__ import annotations

import argparse
import gzip
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_NAMES
from amc_jax.atoms import HOLD
from amc_jax.conventions import LabelKind
from amc_jax.data.labels import load_labels
from amc_jax.data.source import LeRobotSource
from amc_jax.eval import latent_breakdown as bd
from amc_jax.eval import records as rec_lib
from amc_jax.eval.stats import wilson_interval as wilson
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import episode_family
from amc_jax.sim.vocab import BOX_COLORS
from amc_jax.sim.vocab import FRUITS

FEATURES = ("state", "state + images", "images", "state + motion", "state + time")
PIXELS = 32  # the tiny variant's SigLIP side
PCA_DIMS = 32
TEXT_KEYS = ("text", "template")
_BLANKS = {**{w: "<fruit>" for w in FRUITS}, **{w: "<colour>" for w in BOX_COLORS}}


def template(text: str) -> str:
    """The text with its object and box-colour words blanked."""
    return " ".join(_BLANKS.get(w, w) for w in text.split())


def _codes(labels, frames: np.ndarray) -> np.ndarray:
    """(N, 2) code per row and arm: the single atom, HOLD, or -1 (dual, drop, none)."""
    out = np.full((len(frames), len(ARMS)), -1, np.int64)
    for i, f in enumerate(frames):
        lab = labels.get(int(f))
        for k in range(len(ARMS)):
            kind = int(lab["label_kind"][k])
            if kind == LabelKind.SINGLE:
                out[i, k] = int(np.argmax(lab["label_weights"][k]))
            elif kind == LabelKind.HOLD:
                out[i, k] = HOLD
    return out


def _pixels(src: LeRobotSource, frames: np.ndarray) -> np.ndarray:
    """(N, 3 * 32 * 32 * 3) cameras at 32 pixels (block means of the stored frames), in [0, 1]."""
    cams = []
    for key in src.cameras.values():
        if key is None:
            continue
        parts = []
        for s in range(0, len(frames), 256):  # decoded in slices: a whole split at 96 pixels is gigabytes
            imgs = np.asarray(src.dataset.images(key, [int(f) for f in frames[s : s + 256]]), np.float32) / 255.0
            n, h, w, c = imgs.shape
            if h % PIXELS or w % PIXELS:
                raise ValueError(f"{key}: {h}x{w} frames are not a multiple of {PIXELS} pixels")
            imgs = imgs.reshape(n, PIXELS, h // PIXELS, PIXELS, w // PIXELS, c).mean(axis=(2, 4))
            parts.append(imgs.reshape(n, -1))
        cams.append(np.concatenate(parts))
    return np.concatenate(cams, axis=1)


class Rows:
    """The rows of one split: frames, episodes, native texts, codes and the raw feature blocks."""

    def __init__(self, ds, labels, split: str, lag: int, images: bool):
        src = LeRobotSource(ds, splits=(split,), with_images=True, wrench_key=None, labels=labels)
        self.frames = np.asarray(src.frames)
        self.episodes = np.array([ds.episode_of(int(f)) for f in self.frames])
        self.family = np.array([episode_family(ds.episode_meta(int(e)), int(e)) for e in self.episodes])
        self.text = np.array([src.prompt(i) for i in range(len(src))])
        self.template = np.array([template(t) for t in self.text])
        self.codes = _codes(labels, self.frames)
        states = np.asarray(src.raw_states, np.float64)
        self.state = states[self.frames]
        first = {}  # each episode's first frame among these rows: the lag stops there
        for f, e in zip(self.frames, self.episodes):
            first[e] = min(first.get(e, f), f)
        back = np.array([max(first[e], f - lag) for f, e in zip(self.frames, self.episodes)])
        self.motion = states[self.frames] - states[back]
        self.time = np.zeros(len(self.frames))  # frames since this (episode, text) run began
        for i in range(1, len(self.frames)):
            same = self.episodes[i] == self.episodes[i - 1] and self.text[i] == self.text[i - 1]
            self.time[i] = self.time[i - 1] + 1 if same else 0
        self.pixels = _pixels(src, self.frames) if images else None


def _features(name: str, rows: Rows, fit: Rows, pca) -> np.ndarray:
    def z(x, ref):
        mu, sd = ref.mean(0), ref.std(0)
        return (x - mu) / np.where(sd > 1e-9, sd, 1.0)

    blocks = []
    if name.startswith("state"):
        blocks.append(z(rows.state, fit.state))
    if name == "state + motion":
        blocks.append(z(rows.motion, fit.motion))
    if name == "state + time":
        blocks.append(z(rows.time[:, None], fit.time[:, None]) * np.sqrt(rows.state.shape[1]))  # one block's weight
    if "images" in name:
        mean, comps = pca
        img = (rows.pixels - mean) @ comps.T
        ref = (fit.pixels - mean) @ comps.T
        blocks.append(z(img, ref) * np.sqrt(rows.state.shape[1] / comps.shape[0]))  # as much weight as the state
    return np.concatenate(blocks, axis=1)


def knn_codes(train_x, train_codes, query_x, k: int) -> np.ndarray:
    """Majority code of the k nearest training rows (Euclidean; ties to the nearest row's code)."""
    out = np.empty(len(query_x), np.int64)
    for s in range(0, len(query_x), 512):
        q = query_x[s : s + 512]
        d = (q**2).sum(1)[:, None] - 2 * q @ train_x.T + (train_x**2).sum(1)[None]
        nn = np.argsort(d, axis=1)[:, :k]
        for j, row in enumerate(train_codes[nn]):
            vals, counts = np.unique(row, return_counts=True)
            best = vals[counts == counts.max()]
            out[s + j] = row[0] if row[0] in best else best[0]
    return out


def _policy_hits(path: str) -> dict:
    """(arm, frame) -> hit of the latent protocol's single-atom direction records (a file, or its directory)."""
    _, recs = rec_lib.read_records(path, "latent")
    return bd.direction_hits(recs)


def probe(dataset: str, *, k: int = 5, lag: int = 5, images: bool = True, latent: dict | None = None) -> dict:
    ds = LeRobotDataset(dataset)
    labels = load_labels(dataset, int(ds.num_frames))
    train = Rows(ds, labels, "train", lag, images)
    held = Rows(ds, labels, "heldout", lag, images)
    pca = None
    if images:
        mean = train.pixels.mean(0)
        _, _, vt = np.linalg.svd(train.pixels[:: max(1, len(train.frames) // 4000)] - mean, full_matrices=False)
        pca = (mean, vt[:PCA_DIMS])
    policies = {name: _policy_hits(path) for name, path in (latent or {}).items()}
    feats = [f for f in FEATURES if images or "images" not in f]
    cells = []
    for key, name in ((key, name) for key in TEXT_KEYS for name in feats):
        xt, xh = _features(name, train, train, pca), _features(name, held, train, pca)
        tk, hk = getattr(train, key), getattr(held, key)
        for a, arm in enumerate(ARMS):
            pred = np.full(len(held.frames), -1)  # -1: the key has no training row of a nameable code
            for text in np.unique(hk):
                q = (hk == text) & (held.codes[:, a] >= 0)
                t = (tk == text) & (train.codes[:, a] >= 0)
                if q.any() and t.any():
                    pred[q] = knn_codes(xt[t], train.codes[t, a], xh[q], k)
            single = (held.codes[:, a] >= 0) & (held.codes[:, a] != HOLD)
            for fam_name, fam in (("task episodes", held.family != "atomic"), ("atomic", held.family == "atomic")):
                sel = np.flatnonzero(single & fam)
                if not len(sel):
                    continue
                hit = pred[sel] == held.codes[sel, a]
                by_ep = defaultdict(list)
                for i, h in zip(sel, hit):
                    by_ep[held.episodes[i]].append(h)
                ep_ok = sum(np.mean(v) >= 0.5 for v in by_ep.values())
                cell = {"text_key": key, "features": name, "arm": arm, "family": fam_name, "n": int(len(sel)),
                        "hits": int(hit.sum()), "wilson": wilson(int(hit.sum()), len(sel)),
                        "episodes": len(by_ep), "episodes_majority_hit": int(ep_ok),
                        "wilson_episodes": wilson(int(ep_ok), len(by_ep)),
                        "read_as": _read_as(held.codes[sel, a], pred[sel]),
                        "rows": {"frame": held.frames[sel].tolist(), "episode": held.episodes[sel].tolist(),
                                 "code": held.codes[sel, a].tolist(), "read": pred[sel].tolist()}}  # fmt: skip
                cell["policies"] = {}
                for pname, policy in policies.items():
                    pol = [policy.get((arm, int(held.frames[i]))) for i in sel]
                    if any(p is None for p in pol):
                        raise ValueError(f"--latent {pname}: no single-atom record of {arm} for some held-out rows "
                                         "(records of another dataset?)")  # fmt: skip
                    pol = np.array(pol)
                    b, c = int((hit & ~pol).sum()), int((~hit & pol).sum())
                    cell["policies"][pname] = {
                        "hits": int(pol.sum()),
                        "reader_only": b,
                        "policy_only": c,
                        "mcnemar_p": binomtest(b, b + c, 0.5).pvalue if b + c else 1.0,
                    }
                cells.append(cell)
    return {"dataset": dataset, "k": k, "lag": lag, "pixels": PIXELS if images else None, "pca_dims": PCA_DIMS,
            "train_rows": int(len(train.frames)), "heldout_rows": int(len(held.frames)), "cells": cells}  # fmt: skip


def _read_as(truth: np.ndarray, pred: np.ndarray) -> dict:
    """'atom -> read as' counts of the misses, largest first."""
    out = defaultdict(int)
    for t, p in zip(truth, pred):
        if t != p:
            out[f"{ATOM_NAMES[t]} as {ATOM_NAMES[p] if p >= 0 else 'none'}"] += 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1])[:4])


def markdown(res: dict) -> str:
    names = list(res["cells"][0]["policies"]) if res["cells"] else []
    head = "| text key | features | arm | family | n rows | reader | episodes read right (majority) |"
    head += "".join(f" z_M {n} |" for n in names)
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for c in res["cells"]:
        lo, hi = c["wilson"]
        elo, ehi = c["wilson_episodes"]
        row = (f"| {c['text_key']} | {c['features']} | {c['arm']} | {c['family']} | {c['n']} | "
               f"{100 * c['hits'] / c['n']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] | "
               f"{c['episodes_majority_hit']} of {c['episodes']} [{100 * elo:.0f}, {100 * ehi:.0f}] |")  # fmt: skip
        for n in names:  # the policy's d_M on the same rows; reader-only / policy-only hits, exact McNemar p
            q = c["policies"][n]
            row += f" {100 * q['hits'] / c['n']:.0f}% ({q['reader_only']}/{q['policy_only']}, p {q['mcnemar_p']:.1g}) |"
        lines.append(row)
    note = ("\nz_M columns: the policy's nearest-code accuracy on the same rows (rows the reader alone gets / the "
            "policy alone gets, exact McNemar p).\n") if names else ""  # fmt: skip
    return "\n".join(lines) + "\n" + note


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True)
    p.add_argument(
        "--latent",
        action="append",
        default=[],
        metavar="NAME=RECORDS",
        help="the latent protocol's records.jsonl.gz of a z_M on this dataset (repeatable)",
    )
    p.add_argument("--k", type=int, default=5)
    p.add_argument("--lag", type=int, default=5, help="frames back for the motion feature")
    p.add_argument("--no-images", action="store_true")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    latent = {}
    for item in args.latent:
        name, eq, path = item.partition("=")
        if not eq or not name or not path:
            p.error(f"--latent {item!r}: expected NAME=RECORDS")
        latent[name] = path
    res = probe(args.dataset, k=args.k, lag=args.lag, images=not args.no_images, latent=latent)
    md = markdown(res)
    print(md)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        rows = [c.pop("rows") | {k: c[k] for k in ("text_key", "features", "arm", "family")} for c in res["cells"]]
        with gzip.open(out / "rows.jsonl.gz", "wt") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in rows)
        (out / "phase_probe.json").write_text(json.dumps(res, indent=1) + "\n")
        (out / "phase_probe.md").write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
