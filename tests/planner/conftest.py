"""Shared fixtures of the planner tests: a tiny word-level tokenizer and a tiny random Qwen2 model, built offline."""

from __future__ import annotations

import re

import pytest

from amc_jax.planner import core
from amc_jax.sim import vocab


def corpus_words() -> list[str]:
    text = core.PROMPT_TEMPLATE + " " + " ".join(vocab.TASK_TEXT.values())
    for fam in vocab.SUBTASKS:
        text += " " + " ".join(vocab.vocabulary(fam))
    text += " none yes no done drawer opened plug grasped held free closed open"
    return sorted(set(re.findall(r"\w+|[^\w\s]", text)))


@pytest.fixture(scope="session")
def tiny_lm():
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    tokenizers = pytest.importorskip("tokenizers")
    words = ["[PAD]", "[UNK]"] + corpus_words()
    tk = tokenizers.Tokenizer(tokenizers.models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="[UNK]"))
    tk.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
    tok = transformers.PreTrainedTokenizerFast(tokenizer_object=tk, unk_token="[UNK]", pad_token="[PAD]")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matrices: threads only contend for the shared cores (48 s -> 2 s)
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
    model = transformers.Qwen2ForCausalLM(cfg).eval()
    yield model, tok
    torch.set_num_threads(threads)
