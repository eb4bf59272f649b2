"""Train one AMC stage: `python -m amc_jax.train --config configs/zm.py[:tiny] --workdir DIR [--set key=value ...]`.

Builds the model of `route` and `model_variant` (the route registry `amc_jax.nn.routes.build_model`: AMCPolicy, the
plain pi0.5 backbone or ForceVLA), the route's stage mask (`amc_jax.training.stages`), the grain data iterator and the
('data', 'fsdp') mesh, then runs `amc_jax.training.loop.run_stage`: it resumes from `DIR/checkpoints` when a
checkpoint exists (the same command continues a killed run), else initializes from `init_from` (the previous stage)
and/or `openpi_params`. Writes `DIR/config.json`, `DIR/metrics.jsonl`, TensorBoard events in `DIR/tb`,
`DIR/loss_curves.png` and orbax checkpoints with the norm stats, config and robot-model hash as assets.

Before any data or model work the config's rules, the inputs and (on resume) the stored config are checked
(`--allow-config-change` to resume under a different one); SIGTERM / SIGINT save the current step and exit 75;
expected failures print one line (`amc_jax.entry`; WORKSPACE.md "Reliability"). A run holds the workdir lock
(`training.workdir_lock`), records the dataset fingerprint (`amc_jax.lerobot.fingerprint`) in its checkpoints and
teacher table and refuses to resume on other data; a signal before the loop exits 75 at once (nothing to save).
"""

from __future__ import annotations

if __name__ == "__main__":  # first of all: a SIGTERM during the imports below already ends with rc 75 and one line
    from amc_jax import entry as _entry

    _entry.exit_on_startup_signals("python -m amc_jax.train")

import argparse
import hashlib
import logging
import sys
import time
from pathlib import Path

import amc_jax._env  # noqa: F401  (the CPU XLA flag must be set before jax is first imported, below)
from amc_jax import _env

# isort: split
import jax

from amc_jax import config as config_lib
from amc_jax import entry
from amc_jax.data import NormStats
from amc_jax.data import make_dataset
from amc_jax.data import source as source_lib
from amc_jax.lerobot import fingerprint as fp_lib
from amc_jax.nn.routes import build_model
from amc_jax.nn.routes import get_route
from amc_jax.paths import flatten
from amc_jax.paths import unflatten
from amc_jax.tokenizer import tokenizer_asset
from amc_jax.training import checkpoints as ckpt_lib
from amc_jax.training import codebook_record
from amc_jax.training import preflight
from amc_jax.training import sharding as shd
from amc_jax.training import teacher as teacher_lib
from amc_jax.training.dataset_fit import fit_to_dataset
from amc_jax.training.loop import LoopConfig
from amc_jax.training.loop import StageResult
from amc_jax.training.loop import run_stage
from amc_jax.training.model_view import LinenPolicy
from amc_jax.training.stages import route_mask
from amc_jax.training.train_config import TrainConfig
from amc_jax.training.workdir_lock import workdir_lock
from amc_jax.weights import restore_checkpoint

__all__ = ["build_policy", "initialize_distributed", "main", "train"]

log = logging.getLogger("amc_jax.train")


def _robot_hash(path: str | None) -> str:
    if path is None:
        path = str(Path(__file__).parent / "kinematics" / "assets" / "amc_dual_arm.xml")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"robot_xml {p} does not exist")
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _dataset(cfg: TrainConfig, vocab_size: int):
    ds = make_dataset(cfg.data, split="train", seed=cfg.seed, global_batch=cfg.batch_size)
    if cfg.data.fake:
        # Fake batches draw token ids from the full PaliGemma vocabulary; the tiny / small models embed a smaller
        # one, and an out-of-range gather yields NaN. Fold the ids into the model's vocabulary.
        ds = ds.map(lambda b: {**b, "tokenized_prompt": (b["tokenized_prompt"] % vocab_size).astype("int32")})
    return ds


def _vocab_size(cfg: TrainConfig) -> int:
    from amc_jax.nn.config import get_variant

    return get_variant(cfg.model_variant).vocab_size


def _norm_stats_json(cfg: TrainConfig) -> dict | None:
    if cfg.data.fake:
        return None
    return NormStats.load(cfg.data.norm_stats_path).to_json()


def _init_from(cfg: TrainConfig) -> tuple[dict | None, dict | None]:
    """(params to start from or None, the assets of the `init_from` checkpoint or None)."""
    flat: dict = {}
    prev_assets = None
    if cfg.openpi_params:
        flat.update(restore_checkpoint(cfg.openpi_params))
    if cfg.init_from:
        params, prev_assets = ckpt_lib.load_params(cfg.init_from)
        flat.update(flatten(params))
    if not flat:
        return None, prev_assets
    return unflatten(flat), prev_assets


def _zm_teacher(cfg: TrainConfig, workdir: Path, policy, init_params, init_from, has_ckpt: bool,
                fingerprint: dict | None = None):  # fmt: skip
    """The frozen z_T teacher table of a z_M run (`training.teacher`), or None where the loss computes it online.

    Computed once from the z_T parameters (`init_from`) before the first update and kept in the workdir, so a
    resumed run reads the table of its own start rather than recomputing it from drifted parameters. A table made
    from other data (dataset fingerprint) or, before the first save, from another z_T checkpoint is recomputed
    with a one-line warning, never used."""
    if cfg.stage != "zm" or cfg.route != "amc" or cfg.loss.teacher != "zt" or cfg.data.fake:
        return None
    path = workdir / teacher_lib.FILENAME
    source = None
    if path.is_file():
        table = teacher_lib.TeacherTable.load(path)
        source = None if has_ckpt or not cfg.init_from else _teacher_source(cfg)
        stale = teacher_lib.stale_reasons(table, fingerprint, source)
        if stale is None:
            fp_lib.warn_unrecorded(f"z_M teacher table {path}")
        if not stale:
            log.info(
                "z_M teacher: %s (%d rows, from %s)", path, table.meta.get("rows", -1), table.meta.get("init_from")
            )
            return table
        if not cfg.init_from:
            why = "; ".join(stale)
            raise ValueError(
                f"{path} was made from other data ({why}) and there is no init_from (the z_T checkpoint) to "
                "recompute it from; set init_from, or --set loss.teacher=online"
            )
        log.warning("z_M teacher %s is stale (%s): recomputing it from %s", path, "; ".join(stale), cfg.init_from)
        if init_from is None:  # resuming: the z_T parameters were not loaded
            init_from = _init_from(cfg)[0]
    elif has_ckpt:
        raise FileNotFoundError(
            f"{path} is missing: this z_M run has checkpoints but no frozen z_T teacher table (it started before "
            "the teacher existed, or the file was deleted); resume with --set loss.teacher=online, or start afresh"
        )
    if not cfg.init_from:
        log.warning("z_M without init_from: no z_T parameters to take the teacher from; it is computed online")
        return None
    flat = flatten(init_from)
    missing = set(flatten(jax.eval_shape(init_params, jax.random.key(0)))) - set(flat)
    if missing:  # e.g. an openpi backbone without AMC heads: complete the tree with the run's own init
        full = flatten(jax.jit(init_params)(jax.random.key(cfg.seed)))
        flat = {**full, **flat}
    n = source_lib.open_dataset(cfg.data.dataset).num_frames
    t0 = time.perf_counter()
    batch = max(teacher_lib.BATCH_SIZE, cfg.batch_size)
    meta = {**(source or _teacher_source(cfg)), fp_lib.FINGERPRINT_KEY: fingerprint}
    table = teacher_lib.compute_teacher(policy, unflatten(flat), cfg.data, num_frames=int(n),
                                        atomic_kinds=tuple(cfg.loss.atomic_kinds), batch_size=batch,
                                        meta=meta)  # fmt: skip
    log.info("z_M teacher: frozen z_T directions of %d rows on their atomic prompts in %.1f s (batch %d) -> %s",
             table.meta["rows"], time.perf_counter() - t0, batch, path)  # fmt: skip
    if jax.process_index() == 0:
        table.save(path)
    return table


def _teacher_source(cfg: TrainConfig) -> dict:
    """Which z_T checkpoint a teacher table comes from: the `init_from` path and its step."""
    step, _ = ckpt_lib.load_assets(cfg.init_from)
    return {"init_from": str(cfg.init_from), "init_from_step": int(step)}


def _note_fine_tuning(init_from: str, prev_assets: dict, fingerprint: dict) -> None:
    """One line when `init_from` was trained on other data (fine-tuning onto a new dataset is allowed)."""
    recorded = prev_assets.get(fp_lib.FINGERPRINT_KEY)
    if recorded is None:
        fp_lib.warn_unrecorded(f"init_from {init_from}")
        return
    changes = fp_lib.differences(recorded, fingerprint)
    if changes:
        log.info("init_from %s was trained on other data (%s): fine-tuning onto this dataset", init_from,
                 "; ".join(changes))  # fmt: skip


def build_policy(cfg: TrainConfig, model) -> LinenPolicy:
    """The training objectives' view of `model` (`model_view.Policy`): vision-free image mode and the route's extra
    encode inputs (ForceVLA: the current wrench)."""
    route = get_route(cfg.route)
    route.check_model(model)
    return LinenPolicy(model, vision_free_images=cfg.vision_free_images, encode_kwargs_fn=route.encode_kwargs)


def train(cfg: TrainConfig, workdir: str | Path, *, allow_config_change: bool = False) -> StageResult:
    """Run (or resume) the stage described by `cfg` in `workdir`.

    Before any data or model work: the inputs must exist and a resume must keep the stored config's run-changing
    fields (`amc_jax.training.preflight`; `allow_config_change` lets it continue under the new config)."""
    workdir = Path(workdir)
    preflight.check_inputs(cfg)
    cfg = fit_to_dataset(cfg)  # the robot's state layout, no wrench stream -> force route off, fps warning
    # one process per workdir (a second is refused at once, naming the holder); released when train() returns
    with workdir_lock(workdir, enabled=jax.process_index() == 0):
        return _train_locked(cfg, workdir, allow_config_change)


def _train_locked(cfg: TrainConfig, workdir: Path, allow_config_change: bool) -> StageResult:
    # what the run trains on: checked against the checkpoint on resume, recorded in every artifact it writes
    fingerprint = None if cfg.data.fake else fp_lib.dataset_fingerprint(cfg.data.dataset)
    preflight.check_resume(cfg, workdir, allow_change=allow_config_change, fingerprint=fingerprint)
    if jax.process_index() == 0:
        config_lib.save_config(cfg, workdir)
    # the data opens (and is validated) before the model is built: a bad frame fails in seconds
    dataset = _dataset(cfg, _vocab_size(cfg))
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
        fp_lib.FINGERPRINT_KEY: fingerprint,
    }
    init_from, prev_assets = (None, None) if has_ckpt else _init_from(cfg)
    if prev_assets is not None and fingerprint is not None:
        _note_fine_tuning(cfg.init_from, prev_assets, fingerprint)
    assets = codebook_record.carry(assets, prev_assets)  # the first stage's random codebook travels on
    policy = build_policy(cfg, model)
    table = _zm_teacher(cfg, workdir, policy, init_params, init_from, has_ckpt, fingerprint)
    if table is not None:
        dataset = dataset.map(teacher_lib.attach(table))
    return run_stage(
        loop,
        policy=policy,
        init_params=init_params,
        mask=mask,
        loss_cfg=cfg.loss,
        schedule=cfg.schedule,
        optim_cfg=cfg.optim,
        data_iter=iter(dataset),
        workdir=workdir,
        mesh=mesh,
        init_from=init_from,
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
    parser.add_argument(
        "--allow-config-change",
        action="store_true",
        help="resume a run under a config that differs in run-changing fields (batch, steps, schedule, model)",
    )
    args = parser.parse_args(argv)
    _env.enable_compilation_cache()
    cfg = config_lib.config_from_args(args)
    if not isinstance(cfg, TrainConfig):
        parser.error(f"{args.config} does not build a TrainConfig (got {type(cfg).__name__})")
    if cfg.distributed:
        initialize_distributed(cfg)
    log.info("stage %s, route %s, model %s, %d devices (%s)", cfg.stage, cfg.route, cfg.model_variant,
             jax.device_count(), jax.devices()[0])  # fmt: skip
    t0 = time.perf_counter()
    res = train(cfg, args.workdir, allow_config_change=args.allow_config_change)
    print(f"stage {cfg.stage}: step {res.step}; checkpoints in {res.checkpoint_dir}; loss curves: {res.plot}")
    if res.first_step_s is not None:  # issue 28: where a run's time goes (set-up and compile vs training)
        rate = (
            ""
            if res.steps_per_s is None
            else (f"; then {res.steps_per_s:.2f} steps/s = {res.steps_per_s * cfg.batch_size:.1f} samples/s")
        )
        setup = res.loop_started - t0  # data, model, init_from, teacher table
        print(f"stage {cfg.stage}: first step after {setup + res.first_step_s:.1f} s (set-up {setup:.1f} s, then "
              f"{res.first_step_s:.1f} s to the first step's result, compile included){rate}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(entry.run(main, prog="python -m amc_jax.train"))
