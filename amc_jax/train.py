"""Train one AMC stage: `python -m amc_jax.train --config configs/zm.py[:tiny] --workdir DIR [--set key=value ...]`.

Builds the model of `route` and `model_variant` (the route registry `amc_jax.nn.routes.build_model`: AMCPolicy, the
plain pi0.5 backbone or ForceVLA), the route's stage mask (`amc_jax.training.stages`), the grain data iterator and the
('data', 'fsdp') mesh, then runs `amc_jax.training.loop.run_stage`: it resumes from `DIR/checkpoints` when a
checkpoint exists (the same command continues a killed run), else initializes from `init_from` (the previous stage)
and/or `openpi_params`. Writes `DIR/config.json`, `DIR/metrics.jsonl`, TensorBoard events in `DIR/tb`,
`DIR/loss_curves.png` and orbax checkpoints with the norm stats, config and robot-model hash as assets.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import sys
from pathlib import Path

import jax

import amc_jax._env  # noqa: F401  (CPU XLA flag before jax is imported)
from amc_jax import config as config_lib
from amc_jax.nn.routes import build_model
from amc_jax.nn.routes import get_route
from amc_jax.tokenizer import tokenizer_asset
from amc_jax.training import checkpoints as ckpt_lib
from amc_jax.training import losses
from amc_jax.training import sharding as shd
from amc_jax.training.loop import LoopConfig
from amc_jax.training.loop import StageResult
from amc_jax.training.loop import run_stage
from amc_jax.training.stages import route_mask
from amc_jax.training.train_config import TrainConfig

__all__ = ["build_policy", "initialize_distributed", "main", "train"]

log = logging.getLogger("amc_jax.train")


def _robot_hash(path: str | None) -> str:
    if path is None:
        path = str(Path(__file__).parent / "kinematics" / "assets" / "amc_dual_arm.xml")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"robot_xml {p} does not exist")
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _data_iterator(cfg: TrainConfig, vocab_size: int):
    from amc_jax.data import make_dataset

    ds = make_dataset(cfg.data, split="train", seed=cfg.seed, global_batch=cfg.batch_size)
    if cfg.data.fake:
        # Fake batches draw token ids from the full PaliGemma vocabulary; the tiny / small models embed a smaller
        # one, and an out-of-range gather yields NaN. Fold the ids into the model's vocabulary.
        ds = ds.map(lambda b: {**b, "tokenized_prompt": (b["tokenized_prompt"] % vocab_size).astype("int32")})
    return iter(ds)


def _norm_stats_json(cfg: TrainConfig) -> dict | None:
    if cfg.data.fake:
        return None
    from amc_jax.data import NormStats

    return NormStats.load(cfg.data.norm_stats_path).to_json()


def _init_from(cfg: TrainConfig) -> dict | None:
    from amc_jax.training.state import flatten_params

    flat: dict = {}
    if cfg.openpi_params:
        from amc_jax.weights import restore_checkpoint

        flat.update(restore_checkpoint(cfg.openpi_params))
    if cfg.init_from:
        params, _ = ckpt_lib.load_params(cfg.init_from)
        flat.update(flatten_params(params))
    if not flat:
        return None
    from amc_jax.training.state import unflatten_params

    return unflatten_params(flat)


def build_policy(cfg: TrainConfig, model) -> losses.LinenPolicy:
    """The training objectives' view of `model` (`losses.Policy`): vision-free image mode and the route's extra
    encode inputs (ForceVLA: the current wrench)."""
    route = get_route(cfg.route)
    route.check_model(model)
    return losses.LinenPolicy(model, vision_free_images=cfg.vision_free_images, encode_kwargs_fn=route.encode_kwargs)


def train(cfg: TrainConfig, workdir: str | Path) -> StageResult:
    """Run (or resume) the stage described by `cfg` in `workdir`."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    if jax.process_index() == 0:
        config_lib.save_config(cfg, workdir)
    model, init_params, shapes = build_model(cfg)
    mask = route_mask(shapes, cfg.stage, cfg.route)
    mesh = shd.make_mesh(cfg.fsdp)
    loop = LoopConfig(
        num_steps=cfg.num_steps,
        batch_size=cfg.batch_size,
        log_interval=cfg.log_interval,
        save_interval=cfg.save_interval,
        keep=cfg.keep_checkpoints,
        seed=cfg.seed,
        fsdp=cfg.fsdp,
        ema_decay=cfg.ema_decay,
        cf_from=cfg.step_of(cfg.cf_from_frac),
        stabilize_from=cfg.step_of(cfg.stabilize_from_frac),
        async_save=cfg.async_save,
        xla_opt_level=cfg.xla_opt_level,
        min_fsdp_bytes=cfg.min_fsdp_bytes,
    )
    resuming = ckpt_lib.Checkpointer(workdir / "checkpoints", async_save=False)
    has_ckpt = resuming.latest_step() is not None
    resuming.close()
    assets = {
        "config": config_lib.config_to_dict(cfg),
        "norm_stats": _norm_stats_json(cfg),
        "robot_model_sha256": _robot_hash(cfg.robot_xml),
        # the tokenizer travels with the checkpoint: serving needs nothing but the checkpoint directory
        "tokenizer": tokenizer_asset(cfg.data.tokenizer),
    }
    return run_stage(
        loop,
        policy=build_policy(cfg, model),
        init_params=init_params,
        mask=mask,
        loss_cfg=cfg.loss,
        schedule=cfg.schedule,
        optim_cfg=cfg.optim,
        data_iter=_data_iterator(cfg, model.config.vocab_size),
        workdir=workdir,
        mesh=mesh,
        init_from=None if has_ckpt else _init_from(cfg),
        assets=assets,
        progress=cfg.progress,
        tensorboard=cfg.tensorboard,
        route=cfg.route,
    )


def initialize_distributed(cfg: TrainConfig) -> None:
    """`jax.distributed.initialize` before any JAX computation: explicit coordinates for a hand launch, otherwise
    whatever the cluster environment provides (JAX auto-detects SLURM, Open MPI and Cloud TPU)."""
    kw = {}
    if cfg.coordinator_address is not None:
        kw = {"coordinator_address": cfg.coordinator_address, "num_processes": cfg.num_processes,
              "process_id": cfg.process_id}  # fmt: skip
    jax.distributed.initialize(**kw)
    log.info("process %d of %d, %d local devices", jax.process_index(), jax.process_count(), jax.local_device_count())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m amc_jax.train", description=__doc__.splitlines()[0])
    config_lib.add_config_flags(parser)
    parser.add_argument("--workdir", required=True, help="stage directory (checkpoints, metrics, plots)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = config_lib.config_from_args(args)
    if not isinstance(cfg, TrainConfig):
        parser.error(f"{args.config} does not build a TrainConfig (got {type(cfg).__name__})")
    if cfg.distributed:
        initialize_distributed(cfg)
    log.info("stage %s, route %s, model %s, %d devices (%s)", cfg.stage, cfg.route, cfg.model_variant,
             jax.device_count(), jax.devices()[0])  # fmt: skip
    res = train(cfg, args.workdir)
    print(f"stage {cfg.stage}: step {res.step}; checkpoints in {res.checkpoint_dir}; loss curves: {res.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
