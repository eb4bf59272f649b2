"""One training stage end to end: init or resume, jitted sharded steps, metrics, periodic and final checkpoints.

Resume: if `<workdir>/checkpoints` holds a committed step, the state (and the data iterator's position) are restored
onto the abstract sharded state and training continues from there; the rng is folded with the step inside the
train step, so a run killed at any point and resumed reproduces the uninterrupted run's parameters exactly.
Otherwise the state is initialized, optionally from `init_from` (the previous stage's params).

Nothing lost, nothing poisoned:
- SIGTERM / SIGINT (what SLURM and Kubernetes send before a kill; Ctrl-C) set a flag that the loop reads between
  steps: it lets the save in flight commit, saves the current step and raises `amc_jax.entry.TrainingInterrupted`
  (the CLI exits 75 with one line). A second signal acts as it would have without the handler. Multi-process runs
  agree on stopping at the next log step (one tiny all-gather where the loop syncs anyway), so every process saves
  the same step.
- Each step returns an on-device `nonfinite` flag (step.py). The loop reads the flags where it already syncs: on
  log steps and before every save, so a step with a non-finite loss, gradient norm or parameter norm is never saved;
  the run stops with `NonFiniteError` naming the step, the metric and the last good checkpoint. `init_from` is
  checked once (a resumed checkpoint needs no check: its first step would raise the flag).

z_M sub-phases: from step `cf_from` the final-continuation objective (with L_cf) is used, from `stabilize_from` the
final-stabilization one. The phase is a traced function of the step inside the one jitted step (`StageStep.cf_from`),
so a phase switch compiles nothing (issue 28: it used to stall 35 s on the GPU); the L_cf metrics are logged from
`cf_from` on.

Timing: the loop logs the time to the first step (compile included) and, at the end, the steady rate of the steps
after it (steps/s and samples/s); `StageResult.first_step_s` / `steps_per_s` carry them.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from collections.abc import Iterator
from pathlib import Path

import jax
import numpy as np

from amc_jax.data import to_global
from amc_jax.entry import TrainingInterrupted
from amc_jax.entry import exit_interrupted_now
from amc_jax.entry import startup_over
from amc_jax.paths import flatten
from amc_jax.training import checkpoints as ckpt_lib
from amc_jax.training import codebook_record
from amc_jax.training import losses
from amc_jax.training import optim
from amc_jax.training import sharding as shd
from amc_jax.training.metrics import MetricsLogger
from amc_jax.training.model_view import Policy
from amc_jax.training.state import TrainState
from amc_jax.training.state import abstract_train_state
from amc_jax.training.state import init_train_state
from amc_jax.training.step import NONFINITE
from amc_jax.training.step import StageStep
from amc_jax.training.step import jit_train_step
from amc_jax.typing import Params
from amc_jax.typing import PRNGKey
from amc_jax.typing import PyTree

__all__ = ["LoopConfig", "NonFiniteError", "StageResult", "phase_at", "run_stage"]

log = logging.getLogger(__name__)

HEALTH_KEYS = ("loss", "grad_norm", "param_norm")  # what the nonfinite flag covers, named in the error


class NonFiniteError(FloatingPointError):
    """Training produced a non-finite loss, gradient norm or parameter norm; that step was not saved."""


class _StopSignals:
    """SIGTERM / SIGINT set `signum` for the loop to read between steps, instead of killing the process mid-save.

    Installed only in the main thread (signal handlers cannot be set elsewhere). A second signal restores the
    previous handlers and re-raises, so it acts as it would have without this (Ctrl-C twice: KeyboardInterrupt)."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}
        # until this process completes its first step there is nothing to save: a signal then (during the first
        # compile, or waiting for the first batch from data workers the same group signal stopped) exits at once
        self.nothing_to_save = jax.process_count() == 1

    def __enter__(self) -> _StopSignals:
        startup_over()  # from here a signal saves the step (entry.exit_on_startup_signals: before, nothing to save)
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        del frame
        if self.signum is not None:
            self._restore()
            signal.raise_signal(signum)
            return
        if self.nothing_to_save:
            exit_interrupted_now(signal.Signals(signum).name, "before the first training step")
        self.signum = signum
        log.warning("%s received: saving the current step, then exiting (send it again to stop without saving)",
                    self.name)  # fmt: skip

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""

    def _restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def __exit__(self, *exc) -> None:
        self._restore()


def _any_process(flag: bool) -> bool:
    """True on every process if `flag` is True on any (a collective: call it at the same step everywhere)."""
    if jax.process_count() == 1:
        return flag
    from jax.experimental import multihost_utils

    return bool(np.max(multihost_utils.process_allgather(np.int32(flag))))


def _check_finite_host(params: Params, where: str) -> None:
    """Raise NonFiniteError naming the first parameter of a host (numpy) tree with a non-finite value."""
    for path, x in flatten(params).items():
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
            raise NonFiniteError(f"{where}: parameter {path!r} holds non-finite values")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    num_steps: int
    batch_size: int
    log_interval: int = 100
    save_interval: int = 1000
    keep: int | None = 2  # checkpoints kept (the newest)
    seed: int = 0
    fsdp: int = 1  # fsdp axis size of the ('data', 'fsdp') mesh; data = devices // fsdp
    ema_decay: float | None = None
    cf_from: int | None = None  # z_M: first step of the final continuation (adds L_cf)
    stabilize_from: int | None = None  # z_M: first step of the final stabilization (teacher directions)
    async_save: bool = True
    min_fsdp_bytes: int = shd.MIN_FSDP_BYTES
    xla_opt_level: int | None = None  # XLA backend optimization level (0 compiles fastest; CPU tests, quickstart)

    @property
    def compiler_options(self) -> dict | None:
        return None if self.xla_opt_level is None else {"xla_backend_optimization_level": self.xla_opt_level}

    def __post_init__(self):
        if self.num_steps < 1 or self.batch_size < 1:
            raise ValueError(f"need num_steps >= 1 and batch_size >= 1, got {self.num_steps}, {self.batch_size}")
        if self.log_interval < 1 or self.save_interval < 1:
            raise ValueError("log_interval and save_interval must be >= 1")


@dataclasses.dataclass
class StageResult:
    state: TrainState
    workdir: Path
    checkpoint_dir: Path
    step: int
    plot: Path | None
    resumed_from: int | None
    first_step_s: float | None = None  # wall time from the loop's start to the first step's result (compile included)
    steps_per_s: float | None = None  # steady rate of the steps after the first one (None: fewer than 2 steps)
    loop_started: float | None = None  # time.perf_counter() when run_stage started (first_step_s counts from it)


def phase_at(step: int, loop: LoopConfig) -> losses.Phase:
    return losses.Phase(
        counterfactual=loop.cf_from is not None and step >= loop.cf_from,
        stabilize=loop.stabilize_from is not None and step >= loop.stabilize_from,
    )


def run_stage(
    loop: LoopConfig,
    *,
    policy: Policy,
    init_params: Callable[[PRNGKey], Params],
    mask: PyTree,
    loss_cfg: losses.LossConfig,
    schedule: optim.ScheduleConfig,
    optim_cfg: optim.OptimConfig | None = None,
    data_iter: Iterator[dict],
    workdir: str | os.PathLike,
    mesh: jax.sharding.Mesh | None = None,
    init_from: Params | None = None,
    assets: dict | None = None,
    progress: bool = True,
    tensorboard: bool = True,
    stop_after: int | None = None,
    route: str = "amc",
) -> StageResult:
    """Train one stage to `loop.num_steps` updates (resuming if a checkpoint exists); returns the final state.

    `data_iter` yields host batches (numpy, the WORKSPACE layout); if it has `get_state` (a grain iterator) its
    position is checkpointed. `stop_after` (tests) returns after that many updates in this call without the final
    save, as if the process had been killed. `route` selects the objective family (`losses.stage_loss`).
    """
    t_start = time.perf_counter()
    workdir = Path(workdir)
    mesh = shd.make_mesh(loop.fsdp) if mesh is None else mesh
    if loop.batch_size % mesh.size:
        raise ValueError(f"batch_size {loop.batch_size} is not divisible by the {mesh.size} devices of the mesh")
    optim_cfg = optim_cfg or optim.OptimConfig()
    if optim_cfg.fused and mesh.shape[shd.FSDP_AXIS] > 1:
        raise ValueError(f"optim.fused needs a mesh without FSDP (its flat vector has no per-array sharding): {mesh}")
    tx = optim.make_optimizer(optim.make_schedule(schedule), mask, optim_cfg)
    lr_fn = optim.make_schedule(schedule)
    ckpt = ckpt_lib.Checkpointer(workdir / "checkpoints", max_to_keep=loop.keep, async_save=loop.async_save)
    resumable_data = hasattr(data_iter, "get_state")
    rng = jax.random.key(loop.seed)
    init_rng, step_rng = jax.random.split(rng)

    resumed_from = ckpt.newest_good_step(set_aside=True)  # a corrupt newer step: one line, set aside, fall back
    if resumed_from is not None:
        like, sharding = abstract_train_state(
            init_params, tx, mesh, ema_decay=loop.ema_decay, min_fsdp_bytes=loop.min_fsdp_bytes
        )
        restore_iter = data_iter if resumable_data else None
        state, saved = ckpt.restore(like, sharding, step=resumed_from, data_iterator=restore_iter)
        assets = codebook_record.carry(assets, saved)
        log.info("resumed %s from step %d of %d", workdir, resumed_from, loop.num_steps)
    else:
        if init_from is not None:
            _check_finite_host(init_from, "init_from")
        state, sharding = init_train_state(
            init_params,
            tx,
            init_rng,
            mesh,
            ema_decay=loop.ema_decay,
            init_from=init_from,
            min_fsdp_bytes=loop.min_fsdp_bytes,
            compiler_options=loop.compiler_options,
        )
        assets = codebook_record.record(assets, state.params, init_from)  # what "learned" is measured against
    start = int(jax.device_get(state.step))
    if start >= loop.num_steps:
        ckpt.close()
        return StageResult(state, workdir, ckpt.directory, start, None, resumed_from)

    stage_step = StageStep(
        loss=loss_cfg, mask=mask, lr_fn=lr_fn, route=route, cf_from=loop.cf_from, stabilize_from=loop.stabilize_from
    )
    step_fn = jit_train_step(policy, stage_step, mesh, sharding, compiler_options=loop.compiler_options)
    logger = MetricsLogger(
        workdir, loop.num_steps, start_step=start, batch_size=loop.batch_size, tensorboard=tensorboard,
        progress=progress, desc=f"{loss_cfg.stage}",
    )  # fmt: skip
    data_sharding = shd.batch_sharding(mesh)
    done = 0
    step = start
    last_saved = resumed_from
    window: list[dict] = []  # device metrics since the last log: the logged value is their mean (one batch is noise)
    completed = False
    timing: dict[str, float] = {}  # t_first: the first step's result is ready; t_last: the last synced step's

    def check_window() -> None:
        """Fetch the window's metrics (a sync the caller makes anyway) and stop on the first non-finite step."""
        nonlocal window
        window = jax.device_get(window)
        for i, m in enumerate(window):
            if bool(m.get(NONFINITE, False)):
                bad = step - len(window) + i + 1
                what = ", ".join(f"{k} is {float(m[k]):g}" for k in HEALTH_KEYS if k in m and not np.isfinite(m[k]))
                ckpt.wait()
                last = ckpt.latest_step()
                good = f"step {last} in {ckpt.directory}" if last is not None else "none (no checkpoint was written)"
                raise NonFiniteError(
                    f"non-finite training at step {bad} of {workdir}: {what or 'parameter norm overflow'}; that step "
                    f"and the ones after it were not saved; the last good checkpoint is {good}"
                )

    def save() -> None:
        nonlocal last_saved
        check_window()  # never save parameters from a non-finite step
        ckpt.save(state, data_iterator=data_iter if resumable_data else None, assets=assets)
        last_saved = step

    def interrupt(stop: _StopSignals):
        saved = None
        if step != last_saved and step > start:
            save()
            saved = step
        ckpt.wait()  # the save in flight and this one are committed before the process exits
        return TrainingInterrupted(stop.name, step, saved is not None, str(ckpt.directory))

    try:
        with jax.set_mesh(mesh), _StopSignals() as stop:
            while step < loop.num_steps:
                if stop.signum is not None and jax.process_count() == 1:
                    raise interrupt(stop)
                phase = phase_at(step, loop)
                if step > start and phase != phase_at(step - 1, loop):
                    log.info("step %d: z_M phase %s (same compiled step)", step, _phase_name(phase))
                try:
                    host_batch = next(data_iter)
                except StopIteration:
                    raise RuntimeError(f"the data iterator ended after step {step} of {loop.num_steps}") from None
                except Exception:
                    # a group SIGTERM also ends the data workers, and grain reports their death before the loop
                    # sees its own flag: the state at this step is intact, so save it and exit 75 (issue 31.4)
                    if stop.signum is None:
                        time.sleep(0.5)  # the failure path only: let a signal sent with the workers' arrive
                    if stop.signum is not None and jax.process_count() == 1:
                        raise interrupt(stop) from None
                    raise
                batch = _to_device(host_batch, mesh, data_sharding)
                state, metrics = step_fn(state, batch, step_rng)
                stop.nothing_to_save = False
                if not phase.counterfactual:  # the traced phase reports L_cf as 0 before the final continuation
                    metrics = {k: v for k, v in metrics.items() if k not in losses.CF_METRICS}
                if not timing:
                    jax.block_until_ready(metrics["loss"])
                    timing["t_first"] = time.perf_counter()
                    log.info("%s: first step (step %d) after %.1f s, compile included", loss_cfg.stage, step + 1,
                             timing["t_first"] - t_start)  # fmt: skip
                step += 1
                done += 1
                logger.advance()
                window.append(metrics)
                at_log = step % loop.log_interval == 0 or step == loop.num_steps
                if at_log:
                    check_window()
                    timing["t_last"], timing["n_last"] = time.perf_counter(), step
                    host = _window_mean([{k: v for k, v in m.items() if k != NONFINITE} for m in window])
                    window = []
                    logger.log(step, host)
                if stop_after is not None and done >= stop_after:
                    check_window()
                    ckpt.wait()
                    completed = True
                    return StageResult(state, workdir, ckpt.directory, step, None, resumed_from)
                if step % loop.save_interval == 0 or step == loop.num_steps:
                    save()
                if at_log and jax.process_count() > 1 and _any_process(stop.signum is not None):
                    raise interrupt(stop)
        ckpt.wait()
        completed = True
    finally:
        _close(logger, ckpt, ok=completed, plot=stop_after is None)
    first_s, rate = _timing(timing, t_start, start, loop.batch_size, loss_cfg.stage)
    return StageResult(state, workdir, ckpt.directory, step, logger.plot, resumed_from, first_s, rate, t_start)


def _phase_name(phase: losses.Phase) -> str:
    if phase.stabilize:
        return "final stabilization"
    return "final continuation (L_cf)" if phase.counterfactual else "main"


def _timing(timing: dict, t_start: float, start: int, batch: int, stage: str) -> tuple[float | None, float | None]:
    """(time to the first step, steady steps/s after it), logged; the rate counts the steps up to the last log sync
    (their results were fetched there), so it is wall time of finished work, saves included."""
    if "t_first" not in timing:
        return None, None
    first = timing["t_first"] - t_start
    n = timing.get("n_last", start + 1) - (start + 1)
    if n < 1:
        return first, None
    rate = n / max(timing["t_last"] - timing["t_first"], 1e-9)
    log.info("%s: first step after %.1f s (compile included), then %.2f steps/s = %.1f samples/s over %d steps",
             stage, first, rate, rate * batch, n)  # fmt: skip
    return first, rate


def _close(logger: MetricsLogger, ckpt: ckpt_lib.Checkpointer, *, ok: bool, plot: bool) -> None:
    """Close the sinks (the plot only after a completed run); after a failure, a second error while closing (e.g.
    the full disk again) is logged, not chained onto the first."""
    if ok:
        logger.close(plot=plot)
        ckpt.close()
        return
    for close in (lambda: logger.close(plot=False), ckpt.close):
        try:
            close()
        except Exception as e:  # noqa: BLE001 - the original error is the one to report
            log.debug("while closing after an error: %s: %s", type(e).__name__, e)


def _window_mean(window: list[dict]) -> dict:
    """Per key, the mean over the steps of a log interval that report it (a z_M sub-phase adds keys mid-run); a
    non-finite value anywhere in the window makes the mean non-finite, so the loop still stops on it."""
    keys = dict.fromkeys(k for m in window for k in m)
    return {k: float(np.mean([np.asarray(m[k], np.float64) for m in window if k in m])) for k in keys}


def _to_device(batch: dict, mesh, data_sharding) -> dict:
    if jax.process_count() == 1:
        return shd.shard_batch(batch, mesh)
    return to_global(batch, mesh, data_sharding)
