"""Train the small SentencePiece model used by the `tiny` / `small` variants on the simulation's prompt vocabulary.

The corpus is every prompt the simulation can produce, in the exact pi0.5 format of `amc_jax.tokenizer`:
task / subtask texts (`amc_jax.sim.vocab`), templated atomic prompts for every single and dual atom
(`amc_jax.atoms`), the empty prompt, and discretized states covering every bin -1..255. Training is run
single-threaded on an unshuffled, fixed corpus, so it is deterministic (tests/test_tokenizer.py retrains and
compares the serialized model bytes).

    python tools/train_tokenizer.py [--out amc_jax/assets/amc_sp.model] [--vocab-size 512]
"""

from __future__ import annotations

import argparse
import io
import itertools
import sys
from pathlib import Path

import numpy as np

from amc_jax import atoms
from amc_jax.sim import vocab
from amc_jax.tokenizer import format_prompt

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "amc_jax" / "assets" / "amc_sp.model"
VOCAB_SIZE = 512


def prompt_texts() -> list[str]:
    texts = list(vocab.TASK_TEXT.values())
    for fam in vocab.SUBTASKS:
        texts += list(vocab.vocabulary(fam))
    for arm, k in itertools.product(atoms.ARMS, range(atoms.NUM_ATOMS)):
        texts.append(atoms.atom_prompt({arm: k}))
    for kr, kl in itertools.product(range(atoms.NUM_ATOMS), repeat=2):
        texts.append(atoms.atom_prompt({"right": kr, "left": kl}))
    texts.append("")
    return texts


def corpus() -> list[str]:
    """Deterministic training sentences: each text once with a state, plus states covering all 257 bins."""
    rs = np.random.RandomState(0)
    out = []
    texts = prompt_texts()
    for text in texts:
        # normalized states are roughly in [-1, 1]; widen a little so the out-of-range bins appear too
        state = rs.uniform(-1.05, 1.05, size=16)
        out.append(format_prompt(text, state))
    for start in range(0, 257, 16):
        bins = np.arange(start, start + 16) % 257 - 1  # -1..255
        centers = np.where(bins < 0, -1.5, -1.0 + (bins + 0.5) * (2.0 / 256))
        out.append(format_prompt(texts[start % len(texts)], centers))
    return out


def train(vocab_size: int = VOCAB_SIZE) -> bytes:
    import sentencepiece as spm

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(corpus()),
        model_writer=buf,
        vocab_size=vocab_size,
        model_type="bpe",
        character_coverage=1.0,
        byte_fallback=True,
        split_digits=True,
        normalization_rule_name="identity",
        remove_extra_whitespaces=False,
        user_defined_symbols=["\n"],
        # PaliGemma's special ids, so padding with 0 means the same thing for both tokenizers
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        num_threads=1,
        shuffle_input_sentence=False,
        input_sentence_size=0,
        minloglevel=2,
    )
    return buf.getvalue()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--vocab-size", type=int, default=VOCAB_SIZE)
    args = ap.parse_args(argv)
    model = train(args.vocab_size)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_bytes(model)
    print(f"wrote {args.out} ({len(model)} bytes, vocab {args.vocab_size})")


if __name__ == "__main__":
    from amc_jax import entry

    sys.exit(entry.run(main, prog="tools/train_tokenizer.py"))
