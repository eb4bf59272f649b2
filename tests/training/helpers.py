"""Test stand-ins for the training room: a tiny policy with the AMCPolicy method surface and structured fake batches.

The stand-in is a test double (never used by library code): a few Dense layers whose parameter names group like the
real model (vlm_*, expert_*, amc_*, force_*), so stage masks can be expressed as regexes. The batches follow the
WORKSPACE "Training batch" layout; each arm's joint actions are a signed ramp on a joint chosen by its atom, and the
prompt tokens name the atoms, so every stage objective has something learnable.

Axis legend: B batch, H horizon, A action dim (32), Z latent width, M atoms (13), W wrench samples, C channels.
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from amc_jax.ops.sphere import safe_normalize
from amc_jax.ops.sphere import spherical_update
from amc_jax.training.model_view import LinenPolicy

Z, D, M, A, V, S = 8, 32, 13, 32, 40, 6
H = 10
WS, WF, C = 16, 8, 6
P_STEPS = 32  # force predictor horizon (future 120 Hz samples)

# Stage masks as regexes over parameter paths (the real ones live in amc_jax/training/stages.py).
STAGE_REGEX = {
    "zt": r"^(vlm_|expert_|amc_)",
    "zm": r"^(vlm_|expert_|amc_(?!codebook))",
    "b1": r"^(force_encoder|force_predictor)",
    "b2": r"^(expert_|force_adapter)",
}


class Coords(NamedTuple):
    d: jax.Array
    c: jax.Array
    basis: jax.Array
    r: jax.Array
    z_M: jax.Array


class TinyPolicy(nn.Module):
    # The bounds of its two spherical updates (read by the objectives' hinges, as AMCPolicy's).
    theta_max = math.pi / 4
    force_theta_max = math.pi / 4

    def setup(self):
        self.vlm_embed = nn.Embed(V, D)
        self.vlm_state = nn.Dense(D)
        self.vlm_img = nn.Dense(D)
        self.amc_qdir = nn.Dense(2 * Z)
        self.amc_qdetail = nn.Dense(2 * 4)
        self.amc_seeds = self.param("amc_seeds", nn.initializers.normal(1.0), (4, Z))
        self.amc_codebook = self.param("amc_codebook", nn.initializers.normal(1.0), (2, M, Z))
        self.amc_xattn = nn.Dense(D, kernel_init=nn.initializers.normal(0.3))
        self.expert_in = nn.Dense(D)
        self.expert_time = nn.Dense(D)
        self.expert_hidden = nn.Dense(D)
        self.expert_out = nn.Dense(A)
        self.force_encoder = nn.Dense(D)
        self.force_predictor = nn.Dense(P_STEPS * C)
        self.force_adapter = nn.Dense(2 * Z, kernel_init=nn.initializers.normal(0.01))

    def encode(self, batch, *, images="full"):
        """images="drop" withholds vision (image tokens dropped), as AMCPolicy.encode."""
        vision = images == "full"
        tok = self.vlm_embed(batch["tokenized_prompt"])
        m = batch["tokenized_prompt_mask"][..., None].astype(jnp.float32)
        h = jnp.sum(tok * m, 1) / jnp.maximum(jnp.sum(m, 1), 1.0) + self.vlm_state(batch["state"])
        if vision:
            img = jnp.concatenate([jnp.mean(v, axis=(1, 2)) / 255.0 for _, v in sorted(batch["image"].items())], -1)
            h = h + self.vlm_img(img)
        return jnp.tanh(h)

    def coordinates(self, prefix, *, d_override=None):
        b = prefix.shape[0]
        d = safe_normalize(self.amc_qdir(prefix).reshape(b, 2, Z))
        c = jnp.tanh(self.amc_qdetail(prefix).reshape(b, 2, 4))
        base = d if d_override is None else d_override
        basis = jnp.broadcast_to(self.amc_seeds, (b, 2, 4, Z))
        r = 0.5 * jnp.einsum("bak,bakz->baz", c, basis)
        return Coords(d, c, basis, r, spherical_update(base, r, self.theta_max))

    def velocity(self, prefix, x_t, time, z, update_mask=None):
        b = x_t.shape[0]
        h = self.expert_in(x_t) + self.expert_time(time[..., None]) + prefix[:, None]
        h = h + self.amc_xattn(z.reshape(b, 1, 2 * Z))
        return self.expert_out(nn.gelu(self.expert_hidden(nn.gelu(h))))

    def _force_memory(self, wrench):
        b = wrench.shape[0]
        return jnp.tanh(self.force_encoder(wrench[:, :, -4:, :].reshape(b, 2, -1)))

    def force_correct(self, z_m, wrench_slow, wrench_fast, fast_valid, rtc_offset):
        b = z_m.shape[0]
        mem = self._force_memory(wrench_slow) + self._force_memory(wrench_fast * fast_valid[..., None])
        phase = (rtc_offset[:, None, None] / 40.0).astype(jnp.float32)
        z_f = self.force_adapter(jnp.concatenate([mem.reshape(b, -1), phase[:, 0]], -1)).reshape(b, 2, Z)
        return z_f, spherical_update(z_m, z_f, self.force_theta_max)

    def force_predict(self, wrench_slow):
        b = wrench_slow.shape[0]
        return self.force_predictor(self._force_memory(wrench_slow)).reshape(b, 2, P_STEPS, C)

    def __call__(self, batch):
        prefix = self.encode(batch)
        co = self.coordinates(prefix)
        z_f, z_e = self.force_correct(
            co.z_M, batch["wrench_slow"], batch["wrench_fast"], batch["fast_valid"], batch["rtc_offset"]
        )
        self.force_predict(batch["wrench_slow"])
        return self.velocity(prefix, batch["actions"], jnp.zeros(batch["actions"].shape[:2]), z_e)


def make_policy() -> LinenPolicy:
    return LinenPolicy(TinyPolicy(), observation_fn=lambda b: b, codebook_path="amc_codebook")


def make_batch(seed: int, b: int = 8) -> dict[str, np.ndarray]:
    """A structured fake batch in the WORKSPACE layout (numpy)."""
    rs = np.random.default_rng(seed)
    atom = rs.integers(0, M, size=(b, 2))
    kind = rs.choice([0, 1, 1, 2, 3, 4], size=(b, 2))
    kind = np.where(atom == 12, 4, np.where(kind == 4, 1, kind))
    weights = np.zeros((b, 2, M), np.float32)
    for i in range(b):
        for a in range(2):
            if kind[i, a] == 2:
                other = (atom[i, a] + 2) % 12
                weights[i, a, atom[i, a]], weights[i, a, other] = 0.7, 0.3
            elif kind[i, a] == 3:
                w = rs.dirichlet(np.ones(5))
                weights[i, a, rs.choice(M, 5, replace=False)] = w
            elif kind[i, a] in (1, 4):
                weights[i, a, atom[i, a]] = 1.0
    ramp = np.linspace(0, 1, H, dtype=np.float32)
    actions = 0.05 * rs.standard_normal((b, H, A)).astype(np.float32)
    flow_mask = np.zeros((b, H, A), np.float32)
    arm_lo = (8, 0)  # [right, left] joint channels start
    for i in range(b):
        for a in range(2):
            if kind[i, a] != 0:
                j = atom[i, a] % 7
                sign = 1.0 if atom[i, a] % 2 == 0 else -1.0
                actions[i, :, arm_lo[a] + j] += sign * ramp
                flow_mask[i, :, arm_lo[a] : arm_lo[a] + 7] = 1.0
    basis = np.cos(np.pi * (2 * np.arange(H)[None] + 1) * np.arange(3)[:, None] / (2 * H))
    basis *= np.sqrt(2.0 / H)
    basis[0] /= np.sqrt(2.0)
    dct_target = np.einsum("kh,bka->bha", basis, np.einsum("kh,bha->bka", basis, actions)) * (flow_mask > 0)
    tokens = np.stack([atom[:, 0] + 1, atom[:, 1] + 14, kind[:, 0] + 27, kind[:, 1] + 32, np.zeros(b), np.zeros(b)], 1)
    tok_mask = np.zeros((b, S), bool)
    tok_mask[:, :4] = True
    ws = rs.standard_normal((b, 2, WS, C)).astype(np.float32)
    trend = rs.standard_normal((b, 2, 1, C)).astype(np.float32)
    ws[:, :, -4:] += trend
    offset = rs.integers(0, 5, size=(b,)) * 2
    # Fast window: newest WF samples up to frame anchor + offset; future step k follows the slow trend.
    k = 4 * offset[:, None] - WF + np.arange(WF)[None] + 1  # (B, WF)
    wf = ws[:, :, -1:] + 0.2 * trend * k[:, None, :, None]
    fast_valid = np.broadcast_to((k >= 1)[:, None, :], (b, 2, WF))
    return {
        "image": {"base_0_rgb": rs.integers(0, 255, (b, 4, 4, 3), dtype=np.uint8)},
        "image_mask": {"base_0_rgb": np.ones((b,), bool)},
        "state": (0.1 * rs.standard_normal((b, A))).astype(np.float32),
        "tokenized_prompt": tokens.astype(np.int32),
        "tokenized_prompt_mask": tok_mask,
        "actions": actions,
        "label_kind": kind.astype(np.int32),
        "label_weights": weights,
        "dct_target": dct_target.astype(np.float32),
        "flow_mask": flow_mask,
        "wrench_slow": ws,
        "wrench_fast": wf.astype(np.float32),
        "fast_valid": np.ascontiguousarray(fast_valid),
        "rtc_offset": offset.astype(np.int32),
    }


@jax.jit
def init_params(rng):
    """Jitted (one compile instead of one per op when called eagerly)."""
    return TinyPolicy().init(rng, jax.tree.map(jnp.asarray, make_batch(0, 2)))["params"]


def stage_mask(params, stage: str):
    pat = re.compile(STAGE_REGEX[stage])
    from amc_jax.paths import flatten
    from amc_jax.paths import unflatten

    flat = flatten(params)
    return unflatten({k: bool(pat.search(k)) for k in flat})
