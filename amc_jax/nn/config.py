"""Backbone configuration: SigLIP, the two Gemma experts, and the pi0.5 model (SPEC section 1).

Three variants:
  paper  pi0.5 as released by openpi: SigLIP So400m/14 at 224 px (256 tokens per image), gemma_2b prefix expert,
         gemma_300m action expert, vocab 257152; 3.353B parameters.
  small  GPU simulation experiments (~80M): ViT 384/6 at 112 px patch 16, Gemma 512/8 + 256/8, our SentencePiece vocab.
  tiny   CPU unit tests: compiles in seconds.

All experts share depth, num_heads, num_kv_heads and head_dim (the attention is joint over the experts' tokens).

`ModelOptions` is what a training config sets on top of the variant (`TrainConfig.model`): the theta_max bounds of
the two bounded spherical updates. They reach `AMCConfig.theta_max` / `ForceConfig.theta_max` through
`amc_jax.nn.policy.model_from_config(..., options=...)`, and from there the op, the training hinge (which reads the
model's value) and the export's config.json.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from amc_jax.conventions import ACTION_DIM
from amc_jax.conventions import CAMERA_SLOTS
from amc_jax.conventions import THETA_MAX_DEG

PALIGEMMA_VOCAB_SIZE = 257_152
# Size of the committed SentencePiece model amc_jax/assets/amc_sp.model (tests check the two agree).
SIM_VOCAB_SIZE = 512

RematPolicy = Literal[
    "nothing_saveable", "dots_saveable", "save_attention", "offload_attention", "offload_dots", "none"
]
# What each layer keeps for the backward pass (`amc_jax.nn.siglip.remat_policy`): nothing (recompute the layer,
# openpi's default), every matmul output, only the attention outputs (`checkpoint_name(..., "attn_out")`), or the
# attention outputs / the weight matmuls' outputs moved to pinned host memory until the backward pass needs them
# (device memory of nothing_saveable, recompute of save_attention / dots_saveable, at the cost of PCIe traffic).
REMAT_POLICIES = ("nothing_saveable", "dots_saveable", "save_attention", "offload_attention", "offload_dots", "none")


@dataclasses.dataclass(frozen=True)
class SiglipConfig:
    """A ViT in big_vision's SigLIP layout; tokens per image = (image_size // patch_size) ** 2."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch_size: int
    image_size: int

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ValueError(f"SiglipConfig: width {self.width} is not divisible by num_heads {self.num_heads}")
        if self.image_size % self.patch_size:
            raise ValueError(f"SiglipConfig: image_size {self.image_size} is not a multiple of patch {self.patch_size}")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One Gemma expert (openpi `gemma.get_config` fields)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self):
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"GemmaConfig: num_heads {self.num_heads} not divisible by kv heads {self.num_kv_heads}")
        if self.head_dim % 2:
            raise ValueError(f"GemmaConfig: head_dim {self.head_dim} must be even for RoPE")


SIGLIP_VARIANTS: dict[str, SiglipConfig] = {
    "So400m/14": SiglipConfig(width=1152, depth=27, mlp_dim=4304, num_heads=16, patch_size=14, image_size=224),
    "B/16": SiglipConfig(width=768, depth=12, mlp_dim=3072, num_heads=12, patch_size=16, image_size=224),
    "S/16-112": SiglipConfig(width=384, depth=6, mlp_dim=1536, num_heads=6, patch_size=16, image_size=112),
    "mu/8-32": SiglipConfig(width=32, depth=1, mlp_dim=64, num_heads=2, patch_size=8, image_size=32),
}

GEMMA_VARIANTS: dict[str, GemmaConfig] = {
    "gemma_2b": GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_300m": GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
    "small_llm": GemmaConfig(width=512, depth=8, mlp_dim=4096, num_heads=4, num_kv_heads=1, head_dim=128),
    "small_expert": GemmaConfig(width=256, depth=8, mlp_dim=1024, num_heads=4, num_kv_heads=1, head_dim=128),
    "tiny_llm": GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=2, num_kv_heads=1, head_dim=16),
    # Wider than the 32 action channels it denoises: at width 32 the residual stream had to carry the noisy action,
    # the flow time and the context in 32 dims, and its chunks kept a third of the flow noise (issue 16 item 0:
    # 600 z_M updates on two episodes, TCP RMS 72 mm at width 32, 9.8 mm at 128; experiments/imitation).
    "tiny_expert": GemmaConfig(width=128, depth=2, mlp_dim=256, num_heads=2, num_kv_heads=1, head_dim=16),
}


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The pi0.5 backbone (+ the switch for the AMC cross-attention residual built into the action expert)."""

    variant: str
    siglip: SiglipConfig
    llm: GemmaConfig  # expert 0 (PaliGemma)
    expert: GemmaConfig  # expert 1 (action expert)
    vocab_size: int
    action_dim: int = ACTION_DIM
    action_horizon: int = 50
    max_token_len: int = 200
    num_cameras: int = len(CAMERA_SLOTS)
    camera_names: tuple[str, ...] = CAMERA_SLOTS
    dtype: str = "bfloat16"
    param_dtype: str = "float32"
    remat_policy: RematPolicy = "nothing_saveable"
    scan: bool = True  # False keeps the stacked parameter layout but unrolls the layer loop
    amc_xattn: bool = False
    amc_xattn_heads: int = 2
    amc_xattn_head_dim: int = 256
    amc_latent_dim: int = 512
    state_token: bool = False  # a continuous state token (state_proj) ends the prefix (ModelOptions.state_token)

    def __post_init__(self):
        a, b = self.llm, self.expert
        for field in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(a, field) != getattr(b, field):
                raise ValueError(
                    f"ModelConfig {self.variant!r}: experts must share {field} (llm {getattr(a, field)} vs "
                    f"expert {getattr(b, field)})"
                )
        if len(self.camera_names) != self.num_cameras:
            raise ValueError(f"ModelConfig: {len(self.camera_names)} camera names for num_cameras={self.num_cameras}")
        if self.remat_policy not in REMAT_POLICIES:
            raise ValueError(f"ModelConfig: unknown remat_policy {self.remat_policy!r}")
        if self.dtype not in ("bfloat16", "float32", "float16") or self.param_dtype not in ("bfloat16", "float32"):
            raise ValueError(f"ModelConfig: unsupported dtype {self.dtype!r} / param_dtype {self.param_dtype!r}")

    @property
    def image_size(self) -> int:
        return self.siglip.image_size

    @property
    def tokens_per_image(self) -> int:
        return self.siglip.num_patches

    @property
    def prefix_len(self) -> int:
        return self.num_cameras * self.tokens_per_image + self.max_token_len + int(self.state_token)

    def replace(self, **kw) -> ModelConfig:
        return dataclasses.replace(self, **kw)


@dataclasses.dataclass(frozen=True)
class ModelOptions:
    """Per-run model settings on top of the variant (`TrainConfig.model`, `--set model.theta_max_deg=30`).

    theta_max_deg: hard cap of z_M = S(d_M, r_M; theta_max) (paper 45 deg); also the cap of the z_M free-cone hinge.
    force_theta_max_deg: hard cap of z_exec = S(z_M, z_F; theta_max) (paper 45 deg); also the cap of the B2 hinge.
    force_channels: channels per 120 Hz force sample the force encoder reads, 6 (wrench) + the robot's state width;
        None: the variant's (6 + 16, the built-in robot). Set from the robot's layout by `training.dataset_fit`.
    remat_policy: what each layer keeps for the backward pass (`REMAT_POLICIES`; `--set
        model.remat_policy=dots_saveable`); None: the variant's (nothing_saveable). Memory / speed only: the
        values are the same (run-neutral on resume).
    depth, num_heads, num_kv_heads, head_dim: the joint attention of both experts (None: the variant's). The tiny
        variant reads its whole prefix through one 16-wide value head per layer; these widen that path for
        experiments (`--set model.head_dim=64`) without touching the parameter names.
    state_token: one continuous state token (`state_proj`, pi0's) appended to the prefix beside the discrete state
        in the prompt: a model trained from scratch must otherwise parse the state from its digit tokens.
    """

    theta_max_deg: float = THETA_MAX_DEG
    force_theta_max_deg: float = THETA_MAX_DEG
    force_channels: int | None = None
    remat_policy: str | None = None
    depth: int | None = None
    num_heads: int | None = None
    num_kv_heads: int | None = None
    head_dim: int | None = None
    state_token: bool = False

    def __post_init__(self):
        for name in ("theta_max_deg", "force_theta_max_deg"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 < v <= 180.0):
                raise ValueError(f"ModelOptions.{name} must be in (0, 180] degrees, got {v!r}")
        c = self.force_channels
        if c is not None and not (isinstance(c, int) and not isinstance(c, bool) and c >= 6):
            raise ValueError(f"ModelOptions.force_channels must be None or an int >= 6 (6 wrench + state), got {c!r}")
        if self.remat_policy is not None and self.remat_policy not in REMAT_POLICIES:
            raise ValueError(
                f"ModelOptions.remat_policy must be None or one of {REMAT_POLICIES}, got {self.remat_policy!r}"
            )
        for name in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"ModelOptions.{name} must be None or an int >= 1, got {v!r}")

    def variant_overrides(self, base: ModelConfig) -> dict:
        """`get_variant` overrides that apply the remat policy and the architecture fields to the variant `base`
        (empty by default); every route's builder (`amc_jax.nn.routes`) applies them."""
        arch = {k: getattr(self, k) for k in ("depth", "num_heads", "num_kv_heads", "head_dim")}
        arch = {k: v for k, v in arch.items() if v is not None}
        out = {}
        if arch:
            out["llm"] = dataclasses.replace(base.llm, **arch)
            out["expert"] = dataclasses.replace(base.expert, **arch)
        if self.state_token:
            out["state_token"] = True
        if self.remat_policy is not None:
            out["remat_policy"] = self.remat_policy
        return out

    @property
    def theta_max(self) -> float:
        """theta_max of the visual update in radians."""
        return math.radians(self.theta_max_deg)

    @property
    def force_theta_max(self) -> float:
        """theta_max of the force update in radians."""
        return math.radians(self.force_theta_max_deg)


def get_variant(name: str, **overrides) -> ModelConfig:
    """`paper` | `small` | `tiny`, with optional field overrides (e.g. `amc_xattn=True`, `dtype="float32"`)."""
    if name == "paper":
        cfg = ModelConfig(
            variant="paper",
            siglip=SIGLIP_VARIANTS["So400m/14"],
            llm=GEMMA_VARIANTS["gemma_2b"],
            expert=GEMMA_VARIANTS["gemma_300m"],
            vocab_size=PALIGEMMA_VOCAB_SIZE,
            max_token_len=200,
        )
    elif name == "small":
        cfg = ModelConfig(
            variant="small",
            siglip=SIGLIP_VARIANTS["S/16-112"],
            llm=GEMMA_VARIANTS["small_llm"],
            expert=GEMMA_VARIANTS["small_expert"],
            vocab_size=SIM_VOCAB_SIZE,
            max_token_len=96,
        )
    elif name == "tiny":
        cfg = ModelConfig(
            variant="tiny",
            siglip=SIGLIP_VARIANTS["mu/8-32"],
            llm=GEMMA_VARIANTS["tiny_llm"],
            expert=GEMMA_VARIANTS["tiny_expert"],
            vocab_size=SIM_VOCAB_SIZE,
            max_token_len=96,
            dtype="float32",
            amc_xattn_head_dim=16,
            amc_latent_dim=32,
        )
    else:
        raise KeyError(f"unknown model variant {name!r}; known: paper, small, tiny")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg
