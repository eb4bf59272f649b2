"""pi0.5 prompt format, state discretization (vs a brute-force bin search) and the committed SentencePiece model."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from amc_jax.tokenizer import SIM_MODEL_PATH
from amc_jax.tokenizer import PaligemmaTokenizer
from amc_jax.tokenizer import discretize_state
from amc_jax.tokenizer import format_prompt

ROOT = Path(__file__).resolve().parents[1]


def _train_module():
    spec = importlib.util.spec_from_file_location("train_tokenizer", ROOT / "tools" / "train_tokenizer.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_discretize_matches_brute_force():
    rs = np.random.RandomState(0)
    s = np.concatenate([rs.uniform(-1.2, 1.2, 500), [-1.0, 1.0, -1.0 - 1e-9, 0.0, 1.0 - 1e-12]])
    edges = np.linspace(-1, 1, 257)[:-1]  # left edges of the 256 bins
    want = np.array([sum(1 for e in edges if v >= e) - 1 for v in s])
    np.testing.assert_array_equal(discretize_state(s), want)
    assert discretize_state(np.array([-5.0]))[0] == -1 and discretize_state(np.array([5.0]))[0] == 255
    with pytest.raises(ValueError, match="non-finite"):
        discretize_state(np.array([np.nan]))


def test_prompt_format():
    got = format_prompt("  pick_up the\nplug ", np.array([-1.0, 0.0, 0.999]))
    assert got == "Task: pick up the plug, State: 0 128 255;\nAction: "


def test_tokenize_bos_padding_mask_roundtrip():
    tok = PaligemmaTokenizer(max_len=120)
    state = np.linspace(-1, 1, 16)
    ids, mask = tok.tokenize("move the right arm up", state)
    n = int(mask.sum())
    assert ids.dtype == np.int32 and ids.shape == (120,) and mask[:n].all() and not mask[n:].any()
    assert ids[0] == tok.sp.bos_id() == 2 and (ids[n:] == 0).all() and tok.sp.pad_id() == 0
    assert tok.decode(ids[:n]) == format_prompt("move the right arm up", state)
    assert tok.sp.unk_id() not in ids[:n].tolist()
    short = PaligemmaTokenizer(max_len=10)
    ids, mask = short.tokenize("move the right arm up", state)
    assert mask.all() and ids.shape == (10,)
    toks, masks = tok.tokenize_batch(["a", "b"], np.zeros((2, 4)))
    assert toks.shape == (2, 120) and masks.shape == (2, 120)


def test_every_sim_prompt_fits_and_round_trips():
    from amc_jax.nn import get_variant

    mod = _train_module()
    tok = PaligemmaTokenizer(max_len=get_variant("tiny").max_token_len)
    for text in mod.prompt_texts():
        state = np.full(16, 0.95)  # 3-digit bins: the longest encodings
        ids = tok.encode_prompt(text, state)
        assert len(ids) <= tok.max_len, text
        assert tok.decode(ids) == format_prompt(text, state)
        assert tok.sp.unk_id() not in ids


def test_retraining_reproduces_committed_model():
    mod = _train_module()
    assert mod.train(mod.VOCAB_SIZE) == SIM_MODEL_PATH.read_bytes()


def test_missing_model_file():
    with pytest.raises(FileNotFoundError, match="SentencePiece model not found"):
        PaligemmaTokenizer("/nonexistent/tokenizer.model")


def test_a_long_prompt_keeps_the_state_and_the_action_suffix(caplog):
    """A 44,000-character prompt: the task text is cut (at a word end), never the state tokens or "Action: "."""
    import logging

    tok = PaligemmaTokenizer(max_len=96)
    state = np.linspace(-1, 1, 16)
    prompt = "pick up the red plug and insert it into the socket " * 880
    with caplog.at_level(logging.WARNING, logger="amc_jax.tokenizer"):
        ids, mask = tok.tokenize(prompt, state)
        tok.tokenize(prompt, state)  # the same prompt again: no second warning
    n = int(mask.sum())
    text = tok.decode(ids[:n])
    assert text.endswith(format_prompt("", state).split("Task: , ")[1])  # "State: 0 17 ... 255;\nAction: " intact
    assert text.startswith("Task: pick up the red plug") and n <= 96
    kept = text[len("Task: ") : text.index(", State:")]
    assert prompt.startswith(kept) and prompt[len(kept)] == " "  # cut at a word end
    longer = tok.encode_prompt(prompt[: len(kept) + 40], state)
    assert len(longer) > 96  # and not much shorter than what fits
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and f"cut from {len(prompt.strip())} to {len(kept)} characters" in warnings[0]
    # a prompt that fits is untouched
    ids2, mask2 = tok.tokenize("move the right arm up", state)
    assert tok.decode(ids2[: int(mask2.sum())]) == format_prompt("move the right arm up", state)


def test_checkpoint_asset_rebuilds_the_same_tokenizer(tmp_path):
    """A checkpoint carries its SentencePiece model (tokenizer_asset): the rebuilt tokenizer encodes identically, and
    corrupt bytes are refused."""
    from amc_jax.tokenizer import tokenizer_asset
    from amc_jax.tokenizer import tokenizer_from_asset

    asset = tokenizer_asset(None)
    assert asset == tokenizer_asset(SIM_MODEL_PATH)
    tok, ref = tokenizer_from_asset(asset, 48), PaligemmaTokenizer(SIM_MODEL_PATH, 48)
    state = np.linspace(-1.2, 1.2, 16)
    for prompt in ("pick up the apple", "Insert_the plug\n now"):
        for a, b in zip(tok.tokenize(prompt, state), ref.tokenize(prompt, state)):
            np.testing.assert_array_equal(a, b)
    assert tok.serialized() == SIM_MODEL_PATH.read_bytes() and tok.model_path is None
    bad = {**asset, "sha256": "0" * 64}
    with pytest.raises(ValueError, match="do not match their sha256"):
        tokenizer_from_asset(bad, 48)
    with pytest.raises(FileNotFoundError):
        tokenizer_asset(tmp_path / "missing.model")
