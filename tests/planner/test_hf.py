"""TransformersPlanner on a tiny randomly initialized Qwen2 (built offline): scores vs an independent unbatched
forward pass, argmax choice, length normalization, seeded sampling, output in vocabulary, loading from a path."""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.planner import core
from amc_jax.planner.core import Evidence
from amc_jax.planner.core import Memory
from amc_jax.planner.core import Planner
from amc_jax.planner.core import PlannerState
from amc_jax.sim import vocab

pytestmark = pytest.mark.torch


def reference_loglik(model, tok, prompt, option):
    """Sum and count of continuation token log-probs, one plain forward pass on the concatenated ids (float64)."""
    import torch

    p = tok(prompt, add_special_tokens=True)["input_ids"]
    c = tok(" " + option, add_special_tokens=False)["input_ids"]
    ids = torch.tensor([p + c])
    with torch.no_grad():
        logits = model(input_ids=ids).logits[0].double()
    logp = torch.log_softmax(logits, dim=-1)
    total = sum(float(logp[len(p) - 1 + i, c[i]]) for i in range(len(c)))
    return total, len(c)


def prompt_for(family, obs="drawer opened: yes"):
    return core.render_prompt(vocab.TASK_TEXT[family], obs, Memory(("drawer opened",)), None, vocab.vocabulary(family))


@pytest.mark.parametrize("family", ["plug", "fruit"])
def test_scores_match_independent_forward_and_choice_is_argmax(tiny_lm, family):
    from amc_jax.planner.hf import TransformersPlanner

    model, tok = tiny_lm
    voc = vocab.vocabulary(family)
    prompt = prompt_for(family)
    ref = [reference_loglik(model, tok, prompt, u) for u in voc]
    for norm in (False, True):
        be = TransformersPlanner(model, tok, length_normalize=norm)
        want = np.array([t / n if norm else t for t, n in ref])
        prop = be.propose(prompt, voc, PlannerState(), Evidence())
        assert prop.choice == voc[int(np.argmax(want))]
        if not norm:
            s = be.scores(prompt, voc)
            np.testing.assert_allclose(s, want, rtol=1e-4, atol=1e-4)
            assert np.array_equal(s, be.scores(prompt, voc))  # deterministic
        else:
            np.testing.assert_allclose(be.choose(want), int(np.argmax(want)))
    # the two scorings differ only by the token counts
    lengths = np.array([n for _, n in ref])
    assert len(set(lengths.tolist())) > 1


def test_planner_with_lm_stays_in_vocabulary_and_samples(tiny_lm):
    from amc_jax.planner.hf import TransformersPlanner

    model, tok = tiny_lm
    voc = vocab.vocabulary("vase")
    greedy = Planner("vase", vocab.TASK_TEXT["vase"], TransformersPlanner(model, tok))
    outs = [greedy.tick(Evidence({"vase held by the left arm": k > 0})) for k in range(2)]
    assert all(o.subtask in voc and o.source == "backend" for o in outs) and greedy.log == []
    # sampling: seeded, reproducible, matches softmax(s / T) drawn with the same generator
    prompt = prompt_for("vase")
    be = TransformersPlanner(model, tok, temperature=5.0, seed=7)
    s = be.scores(prompt, voc)
    draws = [be.propose(prompt, voc, PlannerState(), Evidence()).choice for _ in range(2)]
    draws += [voc[be.choose(s)] for _ in range(38)]
    rng = np.random.default_rng(7)
    p = np.exp((s - s.max()) / 5.0)
    p /= p.sum()
    assert draws == [voc[int(rng.choice(len(voc), p=p))] for _ in range(40)]
    assert len(set(draws)) > 1  # a high temperature explores
    be.reseed(7)
    assert [voc[be.choose(s)] for _ in range(40)] == draws


def test_load_from_local_path_and_errors(tiny_lm, tmp_path):
    from amc_jax.planner.hf import TransformersPlanner

    model, tok = tiny_lm
    model.save_pretrained(tmp_path / "lm")
    tok.save_pretrained(tmp_path / "lm")
    voc = vocab.vocabulary("plug")
    prompt = prompt_for("plug")
    loaded = TransformersPlanner(str(tmp_path / "lm"))
    np.testing.assert_allclose(
        loaded.scores(prompt, voc), TransformersPlanner(model, tok).scores(prompt, voc), atol=1e-5
    )
    with pytest.raises(FileNotFoundError, match="local paths only"):
        TransformersPlanner(str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="pass a tokenizer"):
        TransformersPlanner(model)
    with pytest.raises(ValueError, match="temperature"):
        TransformersPlanner(model, tok, temperature=-1.0)
    with pytest.raises(ValueError, match="non-empty vocabulary"):
        loaded.scores(prompt, [])
