"""RSS prompt dropout in the data pipeline (`DataConfig.prompt_dropout`): per example, training only, the rate is
right (binomial bound), the null prompt is exactly the tokenizer's "" prompt with the example's discretized state,
kept examples and every other key are bit-identical to the p = 0 pipeline, and the iterator stays deterministic and
exactly resumable."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from amc_jax.data import DataConfig
from amc_jax.data import make_dataset
from amc_jax.data import norm
from amc_jax.data.transforms import NULL_PROMPT
from amc_jax.tokenizer import PaligemmaTokenizer

P = 0.3


@pytest.fixture
def cfg():
    return DataConfig(dataset="/nonexistent", labels=None, image_size=(16, 16), max_token_len=48, read_threads=1,
                      read_buffer=2, vision=False)  # fmt: skip


@pytest.fixture
def stats(dataset):
    return norm.compute_norm_stats(dataset)


def _batches(cfg, dataset, stats, tokenizer, n_batches, batch=64, **kw):
    kw = {"seed": 3, "global_batch": batch, "shard_index": 0, "shard_count": 1, **kw}
    it = iter(make_dataset(cfg, dataset=dataset, norm_stats=stats, tokenizer=tokenizer, **kw))
    return [next(it) for _ in range(n_batches)]


def _cat(batches, key):
    return np.concatenate([b[key] for b in batches])


def test_rate_null_tokens_and_untouched_rest(cfg, dataset, stats):
    # images on and augmented: their rng draws come before the dropout draw and must not move
    cfg = cfg.replace(
        max_token_len=128, vision=True
    )  # the real pi0.5 prompt (text + 16 state bins) must not be truncated
    tok = PaligemmaTokenizer(max_len=cfg.max_token_len)
    on = _batches(cfg.replace(prompt_dropout=P), dataset, stats, tok, 8)
    off = _batches(cfg, dataset, stats, tok, 8)
    t_on, t_off = _cat(on, "tokenized_prompt"), _cat(off, "tokenized_prompt")
    m_on, m_off = _cat(on, "tokenized_prompt_mask"), _cat(off, "tokenized_prompt_mask")
    changed = np.any(t_on != t_off, 1) | np.any(m_on != m_off, 1)
    n = len(changed)
    # every natural prompt is non-empty (the source falls back to the task text), so a change is a dropout
    assert abs(int(changed.sum()) - P * n) < 5 * np.sqrt(n * P * (1 - P)), (int(changed.sum()), n)
    states = _cat(on, "state")
    for i in np.flatnonzero(changed):
        want_t, want_m = tok.tokenize(NULL_PROMPT, states[i, :16])  # what the guided sampler's null pass feeds
        np.testing.assert_array_equal(t_on[i], want_t)
        np.testing.assert_array_equal(m_on[i], want_m)
        assert m_on[i].sum() < m_off[i].sum()  # the task text is gone, the state tokens stay
    for key in on[0]:
        if key in ("tokenized_prompt", "tokenized_prompt_mask"):
            continue
        for x, y in zip(on, off):
            for leaf_x, leaf_y in zip(jax.tree.leaves(x[key]), jax.tree.leaves(y[key]), strict=True):
                np.testing.assert_array_equal(leaf_x, leaf_y, err_msg=key)


def test_deterministic_resumable_and_off_outside_training(cfg, dataset, stats, tokenizer):
    c = cfg.replace(prompt_dropout=P)
    a = _batches(c, dataset, stats, tokenizer, 3, batch=16)
    b = _batches(c, dataset, stats, tokenizer, 3, batch=16)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["tokenized_prompt"], y["tokenized_prompt"])
    other_seed = _batches(c, dataset, stats, tokenizer, 3, batch=16, seed=4)
    assert not all(np.array_equal(x["tokenized_prompt"], y["tokenized_prompt"]) for x, y in zip(a, other_seed))

    it = iter(make_dataset(c, dataset=dataset, norm_stats=stats, tokenizer=tokenizer, seed=3, global_batch=16,
                           shard_index=0, shard_count=1))  # fmt: skip
    next(it)
    state = it.get_state()
    want = [next(it)["tokenized_prompt"] for _ in range(2)]
    fresh = iter(make_dataset(c, dataset=dataset, norm_stats=stats, tokenizer=tokenizer, seed=3, global_batch=16,
                              shard_index=0, shard_count=1))  # fmt: skip
    fresh.set_state(state)
    for w in want:
        np.testing.assert_array_equal(next(fresh)["tokenized_prompt"], w)

    # fresh tokenizers: the iterators above keep prefetching into theirs
    ev_tok = type(tokenizer)(max_len=cfg.max_token_len)
    _batches(c, dataset, stats, ev_tok, 2, batch=16, train=False, num_epochs=1)
    assert ev_tok.calls and all(p != NULL_PROMPT for p, _ in ev_tok.calls)  # evaluation never drops
    all_tok = type(tokenizer)(max_len=cfg.max_token_len)
    _batches(c.replace(prompt_dropout=1.0), dataset, stats, all_tok, 1, batch=16)
    assert all_tok.calls and all(p == NULL_PROMPT for p, _ in all_tok.calls)


def test_bad_rate():
    with pytest.raises(ValueError, match="prompt_dropout"):
        DataConfig(fake=True, prompt_dropout=1.5)
