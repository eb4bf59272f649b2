"""`TrainConfig`: everything one training stage needs, as a frozen dataclass (configs/{zt,zm,b1,b2}.py build it).

Defaults are the paper's (SPEC section 3; stage table `amc_jax.training.stages.STAGES`): batch 256, per-stage steps
and warmup-cosine learning rates, AdamW as openpi. `configs/common.py` derives the per-stage data settings (vision
withheld and the labeled-arm flow mask for z_T) and the `tiny` / `small` variants.
"""

from __future__ import annotations

import dataclasses

from amc_jax.data import DataConfig
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training.stages import get_stage

__all__ = ["TrainConfig"]

MODEL_VARIANTS = ("paper", "small", "tiny")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str = "zm"
    stage: str = "zm"  # zt | zm | b1 | b2
    model_variant: str = "paper"  # amc_jax.nn.config.get_variant name
    data: DataConfig = DataConfig(fake=True)
    batch_size: int = 256
    num_steps: int = 25_000
    peak_lr: float = 2.5e-5
    min_lr: float = 2.5e-6
    warmup_steps: int = 1000
    log_interval: int = 100
    save_interval: int = 1000
    keep_checkpoints: int = 2
    seed: int = 0
    init_from: str | None = None  # previous stage: its workdir, checkpoints dir or one step dir
    openpi_params: str | None = None  # an openpi `params` checkpoint for the backbone (first stage)
    fsdp: int = 1  # mesh ('data', 'fsdp') = (devices // fsdp, fsdp)
    ema_decay: float | None = None
    cf_from_frac: float | None = None  # z_M final continuation (adds L_cf) from this fraction of the steps
    stabilize_from_frac: float | None = None  # z_M final stabilization from this fraction of the steps
    loss: losses.LossConfig = losses.LossConfig()
    optim: optim.OptimConfig = optim.OptimConfig()
    robot_xml: str | None = None  # robot model hashed into the checkpoint assets (None: the built-in robot)
    progress: bool = True
    tensorboard: bool = True
    async_save: bool = True
    xla_opt_level: int | None = None  # 0: fastest compile (CPU smoke runs); None: XLA's default
    min_fsdp_bytes: int = 4 * 2**20  # arrays at least this large are sharded over 'fsdp'
    distributed: bool = False  # call jax.distributed.initialize() first (multi-host; env / SLURM provide the rest)

    def __post_init__(self):
        get_stage(self.stage)
        if self.loss.stage != self.stage:
            raise ValueError(f"loss.stage {self.loss.stage!r} differs from stage {self.stage!r}")
        if self.model_variant not in MODEL_VARIANTS:
            raise ValueError(f"model_variant must be one of {MODEL_VARIANTS}, got {self.model_variant!r}")
        if self.num_steps < 1 or self.batch_size < 1:
            raise ValueError(f"need num_steps >= 1 and batch_size >= 1, got {self.num_steps}, {self.batch_size}")
        optim.ScheduleConfig(self.peak_lr, self.min_lr, self.warmup_steps, self.num_steps)  # validates
        for name in ("cf_from_frac", "stabilize_from_frac"):
            v = getattr(self, name)
            if v is not None and not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
            if v is not None and self.stage != "zm":
                raise ValueError(f"{name} applies to the zm stage only (stage is {self.stage!r})")
        if self.stage == "zt" and self.data.vision:
            raise ValueError("stage zt withholds vision: set data.vision=false")

    @property
    def schedule(self) -> optim.ScheduleConfig:
        return optim.ScheduleConfig(self.peak_lr, self.min_lr, self.warmup_steps, self.num_steps)

    def step_of(self, frac: float | None) -> int | None:
        return None if frac is None else int(round(frac * self.num_steps))
