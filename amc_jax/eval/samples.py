"""Evaluation samples from one dataset split: seeded, balanced selections and their batches (training-batch layout).

The latent analysis and the force ablation read the held-out split (`amc_jax.sim.generate --heldout-episodes`:
training-distribution episodes that training, norm stats and the steering source never read). Selections:
  balanced_selection  per arm, up to `per_kind` single-label and `per_kind` dual-label frames (paper: 900 + 900 per
                      arm), seeded; fewer where the split holds fewer (`available` says how many there were);
  domain_selection    up to `per_domain` frames of each task family (paper: 32 native-subtask samples per domain);
and the batches of a selection, transformed exactly as the evaluation loader would (no augmentation, no prompt
dropout) with a fixed RTC offset.

Axis legend: N source frames of the split, arm axis 2 = [right, left].
"""

from __future__ import annotations

from collections.abc import Iterator
from collections.abc import Sequence

import numpy as np

from amc_jax.conventions import LabelKind
from amc_jax.data import loader
from amc_jax.data import transforms as tf
from amc_jax.lerobot import episode_family

__all__ = ["KINDS", "balanced_selection", "domain_selection", "frame_info", "open_source", "sample_batches",
           "sample_transform"]  # fmt: skip

KINDS = {"single": int(LabelKind.SINGLE), "dual": int(LabelKind.DUAL)}


def open_source(data_cfg, split: str, *, families: Sequence[str] | None = None, dataset=None):
    """The split's random-access source (`amc_jax.data.loader.make_source`), or an error that says how to get one."""
    cfg = data_cfg.replace(families=tuple(families)) if families is not None else data_cfg
    try:
        return loader.make_source(cfg, split=split, dataset=dataset)
    except ValueError as e:
        if "no episodes" not in str(e):
            raise
        hint = (" (generate one with `python -m amc_jax.sim.generate ... --heldout-episodes N`; `--set split=train` "
                "analyses training frames instead, and the tables say so)") if split == "heldout" else ""  # fmt: skip
        raise ValueError(f"the dataset has no episodes in split {split!r} with family in {families}{hint}") from e


def frame_info(src) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(dataset frame, episode, family) per source index."""
    frames = np.asarray(src.frames, np.int64)
    eps = np.asarray(src._eps, np.int64)
    fam = {int(e): episode_family(src.dataset.episode_meta(int(e)), int(e)) for e in src.episodes}
    return frames, eps, np.array([fam[int(e)] for e in eps], dtype=object)


def label_kinds(src) -> np.ndarray:
    """label_kind (N, 2) per source index, from the source's FK labels."""
    return np.stack([np.asarray(src.labels.get(int(f))["label_kind"]) for f in src.frames]).astype(np.int32)


def balanced_selection(label_kind: np.ndarray, per_kind: int, seed: int = 0) -> tuple[dict, dict]:
    """({(arm, kind name): sorted source indices}, {(arm, kind name): how many the split holds}).

    Per arm and kind (single / dual), `per_kind` indices drawn without replacement (all of them when fewer exist),
    each (arm, kind) from its own seeded stream, so one set does not change when another's size does."""
    kind = np.asarray(label_kind)
    if kind.ndim != 2 or kind.shape[1] != 2:
        raise ValueError(f"label_kind must be (N, 2), got {kind.shape}")
    if per_kind < 1:
        raise ValueError(f"per_kind must be >= 1, got {per_kind}")
    chosen, available = {}, {}
    for arm in range(2):
        for k, (name, code) in enumerate(KINDS.items()):
            idx = np.flatnonzero(kind[:, arm] == code)
            available[(arm, name)] = len(idx)
            rng = np.random.default_rng([seed, arm, k])
            pick = rng.choice(idx, size=min(per_kind, len(idx)), replace=False) if len(idx) else idx
            chosen[(arm, name)] = np.sort(pick)
    return chosen, available


def domain_selection(families: np.ndarray, domains: Sequence[str], per_domain: int, seed: int = 0) -> dict:
    """{domain: sorted source indices}: up to `per_domain` frames of each family in `domains`, seeded."""
    fams = np.asarray(families, dtype=object)
    out = {}
    for d, name in enumerate(domains):
        idx = np.flatnonzero(fams == name)
        rng = np.random.default_rng([seed, 1000 + d])
        out[name] = np.sort(rng.choice(idx, size=min(per_domain, len(idx)), replace=False)) if len(idx) else idx
    return out


def sample_transform(cfg, src, stats, tokenizer, rtc_offset: int = 0, *, flow_mask: str | None = None):
    """The evaluation loader's SampleTransform of `cfg` (no augmentation, no prompt dropout) at a fixed RTC offset."""
    return tf.SampleTransform(
        stats=stats, tokenizer=tokenizer, state_dim=src.state_dim, image_size=tuple(cfg.image_size),
        vision=cfg.vision, augment=False, max_token_len=cfg.max_token_len, action_horizon=cfg.action_horizon,
        action_dim=cfg.action_dim, wrench_channels=cfg.wrench_channels, rtc_offsets=cfg.rtc_offsets,
        rtc_offset=rtc_offset, normalize_wrench=cfg.normalize_wrench and cfg.wrench_key is not None,
        flow_mask=flow_mask or cfg.flow_mask,
    )  # fmt: skip


def sample_batches(
    src, indices: Sequence[int] | np.ndarray, transform, batch_size: int, *, min_last: int = 1
) -> Iterator[dict]:
    """Batches of the given source indices in order; a last batch smaller than `min_last` joins the one before."""
    idx = [int(i) for i in indices]
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    cuts = list(range(0, len(idx), batch_size))
    if len(cuts) > 1 and len(idx) - cuts[-1] < min_last:
        cuts.pop()
    for j, a in enumerate(cuts):
        b = cuts[j + 1] if j + 1 < len(cuts) else len(idx)
        rng = np.random.default_rng(0)  # no draw matters without augmentation / dropout; fixed for reproducibility
        yield loader._stack([transform(src[i], rng) for i in idx[a:b]])
