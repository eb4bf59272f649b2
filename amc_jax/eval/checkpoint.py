"""A trained checkpoint opened for inference from its own assets: params, training config, norm stats, tokenizer.

The trainer stores as assets (`amc_jax.train`): the `TrainConfig` (model variant, route, data conventions such as
the action mode, the camera map and the RTC offsets), the norm stats of the training split, the robot-model hash
and the SentencePiece tokenizer itself (`amc_jax.tokenizer.tokenizer_asset`: its bytes and their sha256), so a
checkpoint directory alone is enough to serve it. Checkpoints written before keep loading: without a tokenizer
asset the config's `data.tokenizer` path (None: the committed simulation vocabulary) is read, without a config
asset `config_spec` names the training config, without norm stats `norm_stats` names their JSON file.

The state width is the one the checkpoint was trained with (the width of its state norm stats), not a default, so a
14-D robot loads as well as the built-in 16-D one.

`load_policy(checkpoint, PolicyOptions(...))` is the one way from a checkpoint to an `InferencePolicy`: the eval CLI
and the policy server both call it, so a checkpoint evaluated and served samples with the same model and settings.
"""

from __future__ import annotations

import dataclasses
import os

from amc_jax.data.norm import NormStats
from amc_jax.eval.policy import InferencePolicy
from amc_jax.nn.routes import build_model
from amc_jax.nn.routes import get_route
from amc_jax.runtime.backend_jax import InferenceConfig
from amc_jax.tokenizer import SIM_MODEL_PATH
from amc_jax.tokenizer import PaligemmaTokenizer
from amc_jax.tokenizer import tokenizer_from_asset

__all__ = ["PolicyOptions", "TrainedCheckpoint", "inference_config", "load_checkpoint", "load_policy", "train_config"]


def _tokenizer(assets: dict | None, cfg) -> PaligemmaTokenizer:
    asset = (assets or {}).get("tokenizer")
    if asset:
        return tokenizer_from_asset(asset, cfg.data.max_token_len)
    path = cfg.data.tokenizer if cfg.data.tokenizer is not None else SIM_MODEL_PATH
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"the checkpoint has no tokenizer asset and its config's data.tokenizer {path} does not exist here"
        )
    return PaligemmaTokenizer(path, cfg.data.max_token_len)


def train_config(assets: dict | None, config_spec: str | None = None, dataset: str | None = None):
    """The checkpoint's `TrainConfig`: its config asset, or `config_spec` (checkpoints written without assets);
    `dataset` replaces the stored dataset path (None: kept)."""
    from amc_jax.config import config_from_dict
    from amc_jax.config import load_config
    from amc_jax.training.train_config import TrainConfig

    if config_spec is not None:
        return load_config(config_spec, [f"data.dataset={dataset}"] if dataset else [])
    if assets and "config" in assets:
        cfg = config_from_dict(TrainConfig, assets["config"])
        if dataset is not None:
            cfg = dataclasses.replace(cfg, data=cfg.data.replace(dataset=str(dataset), norm_stats=None))
        return cfg
    raise ValueError("the checkpoint stores no config asset: pass --config (e.g. zm.py:tiny)")


@dataclasses.dataclass(frozen=True)
class TrainedCheckpoint:
    path: str
    params: dict
    config: object  # TrainConfig
    stats: NormStats
    tokenizer: PaligemmaTokenizer
    assets: dict

    @property
    def state_dim(self) -> int:
        return int(self.stats["state"].dim)


def load_checkpoint(
    path: str | os.PathLike, *, config_spec: str | None = None, dataset: str | None = None,
    norm_stats: str | None = None, step: int | None = None,
) -> TrainedCheckpoint:  # fmt: skip
    """Params + training config + norm stats + tokenizer of a stage work dir / `checkpoints` dir / one step dir.

    `dataset` (optional) replaces the stored dataset path (the eval protocols that read data need it)."""
    from amc_jax.training.checkpoints import load_params

    params, assets = load_params(path, step)
    assets = dict(assets or {})
    cfg = train_config(assets, config_spec, dataset)
    if norm_stats is not None:
        stats = NormStats.load(norm_stats)
    elif assets.get("norm_stats"):
        stats = NormStats.from_json(assets["norm_stats"])
    elif cfg.data.norm_stats or cfg.data.dataset:
        if not os.path.isfile(cfg.data.norm_stats_path):
            raise FileNotFoundError(f"{path}: no norm-stats asset, and {cfg.data.norm_stats_path} does not exist")
        stats = NormStats.load(cfg.data.norm_stats_path)
    else:
        raise ValueError(f"{path}: the checkpoint stores no norm stats and none were given")
    for key in ("state", "actions"):
        if key not in stats:
            raise KeyError(f"{path}: norm stats lack {key!r}")
    return TrainedCheckpoint(str(path), params, cfg, stats, _tokenizer(assets, cfg), assets)


def inference_config(cfg, stats: NormStats, *, num_steps: int = 10, use_force: bool = True,
                     guidance: float | None = None) -> InferenceConfig:  # fmt: skip
    """The `InferenceConfig` of a training config: its data conventions and the trained state width."""
    return InferenceConfig(
        action_mode=cfg.data.action_mode,
        state_dim=int(stats["state"].dim),
        num_steps=num_steps,
        use_force=use_force and get_route(cfg.route).uses_force,
        rtc_offsets=tuple(cfg.data.rtc_offsets),
        route=cfg.route,
        guidance=guidance,
        wrench_channels=cfg.data.wrench_channels,
        normalize_wrench=cfg.data.normalize_wrench and cfg.data.wrench_key is not None,
    )


@dataclasses.dataclass(frozen=True)
class PolicyOptions:
    """How `load_policy` builds the policy: the eval CLI fills it from `EvalConfig`, the server from `ServeConfig`."""

    num_steps: int = 10  # Euler steps
    # None: on when the route has a force input and its training data a wrench stream (the server's default);
    # True: on wherever the route has a force input (a baseline without one runs force-free); False: off
    use_force: bool | None = None
    guidance: float | None = None  # RSS gamma; None: the checkpoint config's TrainConfig.guidance
    dtype: str | None = None  # compute dtype override of the model (None: the checkpoint's)
    xla_opt_level: int | None = None  # e.g. 0 for fast CPU compiles of tiny models
    config_spec: str | None = None  # training config when the checkpoint has no config asset
    dataset: str | None = None  # replaces the stored dataset path (None: kept; serving and closed loop read none)


def load_policy(checkpoint: str | os.PathLike, options: PolicyOptions = PolicyOptions()):
    """(InferencePolicy, TrainConfig) of a checkpoint directory (params + assets). The policy carries what a caller
    needs besides: its model (`.model.config`), norm stats, tokenizer and `InferenceConfig` (`.cfg`)."""
    ck = load_checkpoint(checkpoint, config_spec=options.config_spec, dataset=options.dataset)
    cfg = ck.config
    route = get_route(cfg.route)
    guidance = options.guidance if options.guidance is not None else cfg.guidance
    route.check_guidance(guidance, "guidance")  # before the model is built: a usage error costs no time
    use_force = options.use_force
    if use_force is None:
        use_force = route.uses_force and cfg.data.wrench_key is not None
    model, _, _ = build_model(cfg)
    if options.dtype is not None:
        model = model.clone(config=model.config.replace(dtype=options.dtype))
    icfg = inference_config(cfg, ck.stats, num_steps=options.num_steps, use_force=use_force, guidance=guidance)
    opts = None if options.xla_opt_level is None else {"xla_backend_optimization_level": int(options.xla_opt_level)}
    return InferencePolicy(model, ck.params, ck.stats, ck.tokenizer, icfg, compiler_options=opts), cfg
