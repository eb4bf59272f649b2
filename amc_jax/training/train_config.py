"""`TrainConfig`: everything one training stage needs, as a frozen dataclass (configs/{zt,zm,b1,b2}.py build it).

Defaults are the paper's (SPEC section 3; stage table `amc_jax.training.stages.STAGES`): batch 256, per-stage steps
and warmup-cosine learning rates, AdamW as openpi. `configs/common.py` derives the per-stage data settings (vision
withheld and the labeled-arm flow mask for z_T) and the `tiny` / `small` variants.

Baselines (configs/baseline_*.py) switch the model with `route` (the registry `amc_jax.nn.routes`): "amc" (AMCPolicy,
the paper's method), "plain" (the plain pi0.5 backbone, no amc/ force/ amc_xattn parameters, plain flow loss; its old
name none still loads and is stored as "plain") or "forcevla" (`amc_jax.nn.forcevla`, force token from the
current wrench); `plain_flow` turns a stage config into a baseline recipe; `vision_free_images` is how the
vision-free stages withhold the images ("drop" the tokens, or "mask" them: slots kept, padding mask 0, LA4VLA);
`guidance` is the RSS guidance scale the evaluation samples with (None: the plain sampler).

`model` (`amc_jax.nn.config.ModelOptions`) holds the per-run model settings on top of `model_variant`: the theta_max
bounds of the two spherical updates (`--set model.theta_max_deg=30 --set model.force_theta_max_deg=30`). The
checkpoint's config asset records them; the model built from the config applies them, the stage objectives' hinges
read them from the model, and the export writes them into its config.json.
"""

from __future__ import annotations

import dataclasses
import math

from amc_jax import config_rules
from amc_jax.data import DataConfig
from amc_jax.nn.config import ModelOptions
from amc_jax.nn.routes import canonical_route
from amc_jax.nn.routes import get_route
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training.model_view import VISION_FREE_IMAGES
from amc_jax.training.stages import check_route
from amc_jax.training.stages import get_stage

__all__ = ["TrainConfig", "plain_flow"]

MODEL_VARIANTS = ("paper", "small", "tiny")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str = "zm"
    stage: str = "zm"  # zt | zm | b1 | b2
    model_variant: str = "paper"  # amc_jax.nn.config.get_variant name
    model: ModelOptions = ModelOptions()  # theta_max bounds of the spherical updates (degrees)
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
    distributed: bool = False  # call jax.distributed.initialize() first (multi-host)
    # Hand launches set all three (one process per host: `--set process_id=$RANK`); left None, JAX reads them from
    # the cluster environment (SLURM, Open MPI, Cloud TPU, or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / ...).
    coordinator_address: str | None = None  # host:port of process 0
    num_processes: int | None = None
    process_id: int | None = None
    route: str = "amc"  # "amc" | "plain" (plain pi0.5; old name none) | "forcevla" (amc_jax.nn.routes)
    vision_free_images: str = "drop"  # vision-free encodes: "drop" image tokens | "mask" them (slots kept, LA4VLA)
    guidance: float | None = None  # RSS: evaluation samples with guided_sample_actions at this gamma (route plain)

    def __post_init__(self):
        # configs and checkpoints written before the rename say route none: store the registry name
        object.__setattr__(self, "route", canonical_route(self.route))
        config_rules.check(self)  # every numeric rule, naming the key (amc_jax/config_rules.py)
        get_stage(self.stage)
        if self.loss.stage != self.stage:
            raise ValueError(f"loss.stage {self.loss.stage!r} differs from stage {self.stage!r}")
        if self.model_variant not in MODEL_VARIANTS:
            raise ValueError(f"model_variant must be one of {MODEL_VARIANTS}, got {self.model_variant!r}")
        if self.optim.fused and self.fsdp > 1:
            raise ValueError(
                f"optim.fused=true flattens the trainable parameters into one vector, which has no per-array "
                f"sharding: it needs fsdp=1 (data parallel), got fsdp={self.fsdp}"
            )
        if self.num_steps < 1 or self.batch_size < 1:
            raise ValueError(f"need num_steps >= 1 and batch_size >= 1, got {self.num_steps}, {self.batch_size}")
        optim.ScheduleConfig(self.peak_lr, self.min_lr, self.warmup_steps, self.num_steps)  # validates
        for name in ("cf_from_frac", "stabilize_from_frac"):
            v = getattr(self, name)
            if v is not None and not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
            if v is not None and self.stage != "zm":
                raise ValueError(f"{name} applies to the zm stage only (stage is {self.stage!r})")
        hand = {k: getattr(self, k) for k in ("coordinator_address", "num_processes", "process_id")}
        given = [k for k, v in hand.items() if v is not None]
        if given and not self.distributed:
            raise ValueError(f"{given} apply to multi-host runs only: also set distributed=true")
        if given and len(given) != 3:
            missing = sorted(set(hand) - set(given))
            raise ValueError(
                f"a hand-launched multi-host run needs coordinator_address, num_processes and process_id "
                f"together; missing {missing} (or set none and let JAX read the cluster environment)"
            )
        if len(given) == 3 and not (self.num_processes >= 1 and 0 <= self.process_id < self.num_processes):
            raise ValueError(f"process_id must be in [0, num_processes), got {self.process_id} of {self.num_processes}")
        if self.stage == "zt" and self.data.vision:
            raise ValueError("stage zt withholds vision: set data.vision=false")
        check_route(self.route, self.stage)
        if self.vision_free_images not in VISION_FREE_IMAGES:
            raise ValueError(f"vision_free_images must be one of {VISION_FREE_IMAGES}, got {self.vision_free_images!r}")
        route = get_route(self.route)
        if not route.amc_objectives:
            for name in ("cf_from_frac", "stabilize_from_frac"):
                if getattr(self, name) is not None:
                    raise ValueError(f"route {self.route!r} trains the plain flow loss: {name} must be None (z_M only)")
        route.check_guidance(self.guidance)
        if self.guidance is not None:
            if not self.data.prompt_dropout > 0:
                raise ValueError("guidance needs a model trained with null prompts: set data.prompt_dropout > 0")
            if not math.isfinite(self.guidance):
                raise ValueError(f"guidance must be finite, got {self.guidance}")

    @property
    def schedule(self) -> optim.ScheduleConfig:
        return optim.ScheduleConfig(self.peak_lr, self.min_lr, self.warmup_steps, self.num_steps)

    def step_of(self, frac: float | None) -> int | None:
        return None if frac is None else int(round(frac * self.num_steps))


def plain_flow(cfg: TrainConfig, name: str) -> TrainConfig:
    """A `TrainConfig` with every AMC loss term off: the plain flow loss of its stage (baseline recipes).

    z_M stage: teacher / Top-5 / cone weights 0, no final continuation (L_cf) or stabilization sub-phase. z_T stage:
    Two-Way / Top-2 weights 0 and `dct_k` = H, so the DCT "low-pass" keeps every coefficient and its target is the
    action chunk itself (the K = H DCT-II basis is orthonormal and complete). The baseline configs also set
    `route` ("plain" / "forcevla"), which builds a model without the AMC modules and trains `losses.flow_loss`; with
    route "amc" these zero weights leave the flow loss with the heads still conditioning the expert.
    """
    if cfg.stage not in ("zt", "zm"):
        raise ValueError(f"plain_flow: baselines reuse the zt or zm stage, got {cfg.stage!r}")
    loss = dataclasses.replace(cfg.loss, w_two_way=0.0, w_top2=0.0, w_teacher=0.0, w_top5=0.0, w_cone=0.0, w_cf=0.0)
    data = cfg.data
    if cfg.stage == "zt":
        data = dataclasses.replace(data, dct_k=data.action_horizon)
    return dataclasses.replace(cfg, name=name, loss=loss, data=data, cf_from_frac=None, stabilize_from_frac=None)
