"""Constrained causal-LM planner backend on Hugging Face `transformers` (torch), for any local model path.

Constrained decoding by scoring: for the fixed prompt x (`amc_jax.planner.core.render_prompt`) and every
vocabulary entry u_k, the backend computes the continuation log-likelihood

    s_k = sum_{i=1..n_k} log p(c_{k,i} | x, c_{k,<i})        (c_k = tokens of " " + u_k)
    s_k / n_k                                                (length_normalize=True: mean token log-prob)

in one batched forward pass over the vocabulary, and picks argmax_k s_k (temperature 0) or samples k from
softmax(s / temperature) (for the "within five queries" boundary protocol). Prompt and continuation are tokenized
separately and concatenated (prompt with the tokenizer's special tokens, continuation without), so every entry
is scored under the same prompt tokens whatever the tokenizer's merges at the boundary.

Unlike the paper, the LM does not free-write the memory M_j: the planner core updates it from the chosen subtask
and the reader's evidence (`core.update_memory`). torch and transformers are imported only when this backend is
built, so the core planner works without them.

Axis legend: K vocabulary entries, S padded sequence length, V token vocabulary.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from amc_jax.planner.core import Evidence
from amc_jax.planner.core import PlannerState
from amc_jax.planner.core import Proposal


class TransformersPlanner:
    """Backend scoring every vocabulary entry with a causal LM.

    model_path_or_model: a local directory (loaded with `AutoModelForCausalLM.from_pretrained(...,
    local_files_only=True)`, nothing downloaded) or a loaded `PreTrainedModel`; tokenizer: a tokenizer, or None to
    load it from the same path. temperature 0 = argmax (deterministic); > 0 samples with a seeded generator that
    advances between calls (reset with `reseed`).
    """

    def __init__(
        self,
        model_path_or_model: Any,
        tokenizer: Any = None,
        *,
        length_normalize: bool = False,
        temperature: float = 0.0,
        seed: int = 0,
        device: str = "cpu",
        dtype: str | None = None,
    ):
        import torch
        import transformers

        self._torch = torch
        if isinstance(model_path_or_model, (str, Path)):
            path = Path(model_path_or_model)
            if not path.exists():
                raise FileNotFoundError(f"TransformersPlanner: model path {path} does not exist (local paths only)")
            kwargs = {"local_files_only": True}
            if dtype is not None:
                kwargs["torch_dtype"] = getattr(torch, dtype)
            model = transformers.AutoModelForCausalLM.from_pretrained(str(path), **kwargs)
            if tokenizer is None:
                tokenizer = transformers.AutoTokenizer.from_pretrained(str(path), local_files_only=True)
        else:
            model = model_path_or_model
        if tokenizer is None:
            raise ValueError("TransformersPlanner: pass a tokenizer when giving a model object")
        if not (temperature >= 0.0 and np.isfinite(temperature)):
            raise ValueError(f"temperature must be a finite number >= 0, got {temperature!r}")
        self.model = model.to(device).eval()
        self.tokenizer = tokenizer
        self.device = device
        self.length_normalize = bool(length_normalize)
        self.temperature = float(temperature)
        self.reseed(seed)
        pad = getattr(tokenizer, "pad_token_id", None)
        self.pad_id = int(pad) if pad is not None else 0  # padded positions are masked and never scored

    def reseed(self, seed: int) -> None:
        self.rng = np.random.default_rng(int(seed))

    def _ids(self, text: str, special: bool) -> list[int]:
        ids = self.tokenizer(text, add_special_tokens=special)["input_ids"]
        return [int(i) for i in ids]

    def scores(self, prompt: str, vocabulary: Sequence[str]) -> np.ndarray:
        """s_k (K,) float64 for every entry, batched over the vocabulary (see module docstring)."""
        torch = self._torch
        if not vocabulary:
            raise ValueError("scores needs a non-empty vocabulary")
        p_ids = self._ids(prompt, special=True)
        if not p_ids:
            raise ValueError("the prompt tokenized to no tokens")
        conts = [self._ids(" " + u, special=False) for u in vocabulary]
        empty = [u for u, c in zip(vocabulary, conts) if not c]
        if empty:
            raise ValueError(f"vocabulary entries tokenized to no tokens: {empty}")
        seqs = [p_ids + c for c in conts]
        S = max(len(s) for s in seqs)
        ids = torch.full((len(seqs), S), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(seqs), S), dtype=torch.long)
        for k, s in enumerate(seqs):  # right padding: causal attention never lets a real token see a pad
            ids[k, : len(s)] = torch.tensor(s)
            mask[k, : len(s)] = 1
        with torch.no_grad():
            logits = self.model(input_ids=ids.to(self.device), attention_mask=mask.to(self.device)).logits
        out = np.empty(len(seqs), dtype=np.float64)
        n0 = len(p_ids)
        for k, c in enumerate(conts):
            # only the continuation positions go through log_softmax: (K, S, V) at once is GBs for a 150k vocab
            pos = torch.arange(n0 - 1, n0 - 1 + len(c), device=logits.device)  # logits at i predict token i + 1
            logp = torch.log_softmax(logits[k, pos].double(), dim=-1)  # (n_k, V)
            total = float(logp[torch.arange(len(c)), torch.tensor(c, device=logits.device)].sum())
            out[k] = total / len(c) if self.length_normalize else total
        return out

    def choose(self, scores: np.ndarray) -> int:
        if self.temperature == 0.0:
            return int(np.argmax(scores))
        z = (scores - scores.max()) / self.temperature
        p = np.exp(z)
        p /= p.sum()
        return int(self.rng.choice(len(scores), p=p))

    def propose(self, prompt: str, vocabulary: Sequence[str], state: PlannerState, evidence: Evidence) -> Proposal:
        s = self.scores(prompt, vocabulary)
        k = self.choose(s)
        return Proposal(choice=vocabulary[k], detail=f"log-likelihood {s[k]:.4g}")
