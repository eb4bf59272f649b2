"""Boundary-level planner evaluation on the built-in simulation (CPU): scripted backend, a tiny random LM (sanity
floor of the LM path), the uniform-guess chance level, and the timing of the scripted transitions.

    python experiments/planner/run_eval.py --plug DIR --vase DIR [--fruit DIR] --out experiments/planner/results

DIR: datasets written by `python -m amc_jax.sim.generate --task plug|vase|fruit --episodes 10 --split both
--ood-episodes 3 --no-images --out DIR`. Writes results.json and results.md under --out.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import re
from pathlib import Path

import numpy as np

from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import select_episodes
from amc_jax.planner import boundary_eval as be
from amc_jax.planner import core
from amc_jax.planner.scripted import ScriptedPlanner
from amc_jax.planner.scripted import scripted_planner
from amc_jax.sim import vocab


def tiny_random_lm(out: Path) -> Path:
    """A randomly initialized 2-layer Qwen2 with a word-level tokenizer over the prompt's words (no download)."""
    import tokenizers
    import torch
    import transformers

    text = core.PROMPT_TEMPLATE + " " + " ".join(vocab.TASK_TEXT.values())
    for fam in vocab.SUBTASKS:
        text += " " + " ".join(vocab.vocabulary(fam))
    words = ["[PAD]", "[UNK]"] + sorted(set(re.findall(r"\w+|[^\w\s]", text)))
    tk = tokenizers.Tokenizer(tokenizers.models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="[UNK]"))
    tk.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
    tok = transformers.PreTrainedTokenizerFast(tokenizer_object=tk, unk_token="[UNK]", pad_token="[PAD]")
    torch.manual_seed(0)
    cfg = transformers.Qwen2Config(
        vocab_size=len(words),
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        intermediate_size=64,
        max_position_embeddings=1024,
    )
    transformers.Qwen2ForCausalLM(cfg).save_pretrained(out)
    tok.save_pretrained(out)
    return out


def transition_timing(family: str, seeds) -> dict:
    """Drive the expert; query the scripted planner at every frame from the 1 Hz loop's state with U_{j-1} = the
    recorded subtask. Returns per-frame agreement and, per boundary, the lead in frames (planner's first frame on
    the new subtask minus the recorded boundary frame; negative = the evidence arrives before the script moves on)."""
    from amc_jax.sim.env import SimEnv

    agree, leads = [], []
    for seed in seeds:
        with SimEnv.make(family, int(seed), render=False) as env:
            planner = scripted_planner(env)
            labels, preds = [], []
            for t, (sub, a) in enumerate(env.task.expert(env, env.layout, env.rng_expert)):
                if t % core.PLANNER_PERIOD_STEPS == 0:
                    planner.tick(env)
                prev = labels[-1] if labels else None
                st = core.PlannerState(planner.state.memory, prev, planner.state.tick)
                preds.append(planner.query(env, st).subtask)
                labels.append(sub)
                env.step_action(a, render=False)
                if env.steps >= env.task.max_steps:
                    break
        agree.append(float(np.mean([p == q for p, q in zip(preds, labels)])))
        starts = [0] + [t for t in range(1, len(labels)) if labels[t] != labels[t - 1]]
        for b_prev, b in itertools.pairwise(starts):
            first = next((t for t in range(b_prev + 1, len(preds)) if preds[t] == labels[b]), None)
            leads.append(None if first is None else first - b)
    ok = [x for x in leads if x is not None]
    return {"episodes": len(agree), "frame_agreement": float(np.mean(agree)), "boundaries": len(leads),
            "lead_frames_median": float(np.median(ok)), "lead_frames_min": int(min(ok)),
            "lead_frames_max": int(max(ok)), "never": leads.count(None)}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--plug", required=True)
    p.add_argument("--vase", required=True)
    p.add_argument("--fruit", default=None)
    p.add_argument("--out", default="experiments/planner/results")
    p.add_argument("--timing-seeds", type=int, default=10)
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {}
    roots = {"plug": a.plug, "vase": a.vase} | ({"fruit": a.fruit} if a.fruit else {})
    fams = list(roots)
    bs = {fam: be.boundaries_from_dataset(d, families=(fam,)) for fam, d in roots.items()}
    for split in ("train", "ood", None):
        sel = [b for fam in bs for b in bs[fam] if split is None or b.meta["episode"] in _episodes(roots[fam], split)]
        res[f"scripted_{split or 'all'}"] = be.evaluate(sel, ScriptedPlanner)
    allb = [b for fam in fams for b in bs[fam]]
    same = [b for fam, d in roots.items() for b in be.boundaries_from_dataset(d, families=(fam,), query_stride=0)]
    res["scripted_same_frame"] = be.evaluate(same, ScriptedPlanner)
    import torch

    from amc_jax.planner.hf import TransformersPlanner

    torch.set_num_threads(1)  # a 2-layer width-32 model: threads only contend

    lm = tiny_random_lm(out / "tiny_random_lm")
    res["tiny_random_lm_greedy"] = be.evaluate(allb, TransformersPlanner(str(lm)))
    res["tiny_random_lm_T1"] = be.evaluate(allb, TransformersPlanner(str(lm), temperature=1.0, seed=0))
    res["uniform_guess_chance"] = {fam: 1 - (1 - 1 / len(vocab.vocabulary(fam))) ** be.MAX_QUERIES for fam in fams}
    res["timing"] = {fam: transition_timing(fam, range(a.timing_seeds)) for fam in fams}
    for v in res.values():
        if isinstance(v, dict) and "results" in v:
            v.pop("results")
    (out / "results.json").write_text(json.dumps(res, indent=1) + "\n")
    md = []
    for k in ("scripted_train", "scripted_ood", "scripted_all", "scripted_same_frame", "tiny_random_lm_greedy",
              "tiny_random_lm_T1"):  # fmt: skip
        md.append(be.report_markdown(res[k], k))
    md.append("uniform guess within 5 queries: " + ", ".join(f"{f} {100 * r:.1f}%" for f, r in
                                                              res["uniform_guess_chance"].items()))  # fmt: skip
    md.append("\ntiming: " + json.dumps(res["timing"], indent=1))
    (out / "results.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


@functools.cache
def _episodes(root: str, split: str) -> frozenset[int]:
    """The dataset's episodes of one split (the reader's selection, as the data pipeline makes it)."""
    return frozenset(select_episodes(LeRobotDataset(root, image_keys=[]), splits=(split,)))


if __name__ == "__main__":
    main()
