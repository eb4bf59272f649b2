"""SentencePiece tokenization of the pi0.5 prompt with the discretized state (openpi.md section a, item 3).

    "Task: {cleaned}, State: {s_0 s_1 ...};\nAction: "   encoded with BOS, right-padded with 0, mask True on tokens

cleaned = prompt.strip() with "_" and "\n" replaced by spaces (case kept); s_i = digitize(state_i,
linspace(-1, 1, 257)[:-1]) - 1, i.e. 256 bins over [-1, 1] with -1 below the range and 255 above it; only the
real (unpadded) state dims are written. The PaliGemma SentencePiece file is a path (real checkpoints); the
simulation uses the small model committed at `amc_jax/assets/amc_sp.model` (`tools/train_tokenizer.py`).
Checkpoints carry their tokenizer as an asset (`tokenizer_asset` / `tokenizer_from_asset`).

A prompt longer than `max_len` tokens is fitted by cutting the task text, never the state tokens or "Action: ":
the longest prefix of the cleaned text (at a word boundary where one is near) whose whole formatted prompt fits, with
a warning saying how much was cut (once per distinct prompt). Only when the state and the frame alone exceed
`max_len` is the encoding cut from the end, with a warning that says so.

Axis legend: S max_len tokens; D state dims.
"""

from __future__ import annotations

import base64
import hashlib
import logging
from pathlib import Path

import numpy as np

SIM_MODEL_PATH = Path(__file__).resolve().parent / "assets" / "amc_sp.model"
_BINS = np.linspace(-1.0, 1.0, 257)[:-1]
MAX_PIECE_CHARS = 16  # SentencePiece's default max_sentencepiece_length (also the PaliGemma model's)

log = logging.getLogger(__name__)


def clean_text(prompt: str) -> str:
    return prompt.strip().replace("_", " ").replace("\n", " ")


def discretize_state(state) -> np.ndarray:
    """256-bin indices in -1..255 of a normalized state (D,)."""
    state = np.asarray(state, np.float64)
    if state.ndim != 1:
        raise ValueError(f"discretize_state expects a 1-D state, got shape {state.shape}")
    if not np.all(np.isfinite(state)):
        raise ValueError(f"discretize_state: non-finite state {state}")
    return np.digitize(state, bins=_BINS) - 1


def format_prompt(prompt: str, state) -> str:
    digits = " ".join(str(int(d)) for d in discretize_state(state))
    return f"Task: {clean_text(prompt)}, State: {digits};\nAction: "


class PaligemmaTokenizer:
    """`tokenize(prompt, state) -> (tokens int32 (S,), mask bool (S,))` for one example."""

    def __init__(self, model_path: str | Path | None = SIM_MODEL_PATH, max_len: int = 200, *,
                 model_proto: bytes | None = None):  # fmt: skip
        """From a SentencePiece file, or from its serialized bytes (`model_proto`, e.g. a checkpoint asset)."""
        import sentencepiece as spm

        if model_proto is not None:
            self._sp = spm.SentencePieceProcessor(model_proto=bytes(model_proto))
            path = None
        else:
            path = Path(model_path)
            if not path.is_file():
                raise FileNotFoundError(f"SentencePiece model not found: {path}")
            self._sp = spm.SentencePieceProcessor(model_file=str(path))
        self.max_len = int(max_len)
        self.model_path = path
        self._warned: dict[int, None] = {}  # prompts already warned about (bounded), so a long prompt warns once

    def serialized(self) -> bytes:
        """The model's serialized bytes (`model_proto=` rebuilds the same tokenizer)."""
        return self._sp.serialized_model_proto()

    @property
    def vocab_size(self) -> int:
        return int(self._sp.get_piece_size())

    @property
    def sp(self):
        return self._sp

    def encode_prompt(self, prompt: str, state) -> list[int]:
        """Untruncated, unpadded ids (BOS first)."""
        return self._sp.encode(format_prompt(prompt, state), add_bos=True)

    def tokenize(self, prompt: str, state) -> tuple[np.ndarray, np.ndarray]:
        ids = self.encode_prompt(prompt, state)
        if len(ids) > self.max_len:
            ids = self._fit(prompt, state, len(ids))
        n = len(ids)
        tokens = np.zeros((self.max_len,), np.int32)
        tokens[:n] = ids
        mask = np.zeros((self.max_len,), bool)
        mask[:n] = True
        return tokens, mask

    def _fit(self, prompt: str, state, n_full: int) -> list[int]:
        """Ids of the prompt with its task text cut to the longest prefix that fits (binary search on characters)."""
        text = clean_text(prompt)
        fits = self.encode_prompt("", state)
        key = hash((prompt, n_full))
        warn_once = key not in self._warned
        if warn_once and len(self._warned) < 4096:
            self._warned[key] = None
        if len(fits) > self.max_len:  # nothing to cut: the frame and state alone are too long
            if warn_once:
                log.warning("prompt of %d tokens truncated to max_len=%d: the state and the 'Action:' suffix alone "
                            "take %d tokens (raise max_len)", n_full, self.max_len, len(fits))  # fmt: skip
            return self.encode_prompt(prompt, state)[: self.max_len]
        # text[:lo] fits; text[:hi + 1] may not. A piece spans at most MAX_PIECE_CHARS characters, so no more than
        # that many per token can fit.
        lo, hi = 0, min(len(text), MAX_PIECE_CHARS * self.max_len)
        while lo < hi:
            mid = (lo + hi + 1) // 2
            ids = self.encode_prompt(text[:mid], state)
            if len(ids) <= self.max_len:
                lo, fits = mid, ids
            else:
                hi = mid - 1
        cut = text.rfind(" ", 0, lo + 1)
        if lo < len(text) and cut >= max(lo - 32, 1):  # end on a word when one ends nearby
            lo, fits = cut, self.encode_prompt(text[:cut], state)
        if warn_once:
            log.warning("prompt of %d tokens exceeds max_len=%d: task text cut from %d to %d characters (%d dropped; "
                        "the state tokens and 'Action:' are kept): %r...", n_full, self.max_len, len(text), lo,
                        len(text) - lo, text[:60])  # fmt: skip
        return fits

    def tokenize_batch(self, prompts, states) -> tuple[np.ndarray, np.ndarray]:
        """(B, S) tokens and mask for B prompts and states (B, D)."""
        states = np.asarray(states)
        if len(prompts) != len(states):
            raise ValueError(f"tokenize_batch: {len(prompts)} prompts for {len(states)} states")
        out = [self.tokenize(p, s) for p, s in zip(prompts, states)]
        return np.stack([t for t, _ in out]), np.stack([m for _, m in out])

    def decode(self, ids) -> str:
        return self._sp.decode([int(i) for i in ids])


def tokenizer_asset(path: str | Path | None) -> dict:
    """A SentencePiece model file (None: the simulation vocabulary) as a JSON checkpoint asset: bytes (base64) and
    their sha256 (`tokenizer_from_asset` rebuilds it)."""
    p = Path(SIM_MODEL_PATH if path is None else path)
    if not p.is_file():
        raise FileNotFoundError(f"tokenizer: SentencePiece model not found at {p}")
    blob = p.read_bytes()
    return {"sentencepiece_b64": base64.b64encode(blob).decode("ascii"), "sha256": hashlib.sha256(blob).hexdigest()}


def tokenizer_from_asset(asset: dict, max_len: int) -> PaligemmaTokenizer:
    """The tokenizer of a `tokenizer_asset` dict; a corrupt asset (sha256 mismatch) is an error."""
    blob = base64.b64decode(asset["sentencepiece_b64"])
    if hashlib.sha256(blob).hexdigest() != asset.get("sha256"):
        raise ValueError("tokenizer asset: the SentencePiece bytes do not match their sha256 (corrupt assets)")
    return PaligemmaTokenizer(None, max_len, model_proto=blob)
