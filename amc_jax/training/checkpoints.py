"""Orbax checkpoints of a training stage: params, train state, data-iterator position and assets.

Layout: `<dir>/<step>/{params, train_state, data, assets}` (openpi-like). `params` holds the parameters used for
inference and as the next stage's `init_from` (the EMA if enabled, else the raw params); `train_state` holds the step
and the optimizer state, plus the raw params when EMA is on. `data` is the grain iterator state (resume continues at
the next batch), `assets` a JSON dict (norm stats, config, robot model hash).

Atomicity: orbax writes each step into a temporary directory and renames it on commit, so a save interrupted by a
kill leaves a `*.orbax-checkpoint-tmp-*` directory that `all_steps()` / `latest_step()` ignore. Restoring checks the
stored shapes and dtypes against the target first and names the first mismatching path; any other restore failure
is re-raised with the checkpoint path.
"""

from __future__ import annotations

import dataclasses
import errno
import os
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from amc_jax.paths import flatten
from amc_jax.training.state import TrainState
from amc_jax.typing import Params
from amc_jax.typing import PyTree

__all__ = ["CheckpointError", "Checkpointer", "load_assets", "load_params"]

ITEMS = ("params", "train_state", "data", "assets")


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, corrupt, or does not match the model, or a save that failed."""


def _disk_full(e: BaseException) -> bool:
    """ENOSPC anywhere in the chain; tensorstore reports it as a ValueError whose text carries the OS error."""
    while e is not None:
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if "No space left on device" in str(e) or "os_error_code='28'" in str(e):
            return True
        e = e.__cause__ or e.__context__
    return False


def _short(e: BaseException) -> str:
    if _disk_full(e):
        return "no space left on device"
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:300] if text else ''}"


def _grain_checkpoint():
    import grain

    return grain.checkpoint


def _item_handlers(params_handler=None) -> dict:
    return {
        "params": params_handler or ocp.StandardCheckpointHandler(),
        "train_state": ocp.StandardCheckpointHandler(),
        "data": _grain_checkpoint().CheckpointHandler(),
        "assets": ocp.JsonCheckpointHandler(),
    }


def _abstract(tree: PyTree, shardings: PyTree | None) -> PyTree:
    if shardings is None:
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def _metadata_tree(meta) -> PyTree:
    return getattr(meta, "tree", meta)


def check_compatible(stored: PyTree, target: PyTree, where: str) -> None:
    """Raise CheckpointError naming the first path whose stored shape/dtype differs from the target's."""
    s_flat = flatten(_metadata_tree(stored))
    t_flat = flatten(target)
    missing = sorted(set(t_flat) - set(s_flat))
    extra = sorted(set(s_flat) - set(t_flat))
    if missing or extra:
        raise CheckpointError(
            f"{where}: structure differs from the model: missing {missing[:5]}, unexpected {extra[:5]}"
        )
    for path, t in t_flat.items():
        s = s_flat[path]
        s_shape, t_shape = tuple(getattr(s, "shape", ())), tuple(getattr(t, "shape", ()))
        if s_shape != t_shape:
            raise CheckpointError(f"{where}: {path!r} is stored with shape {s_shape}, the model expects {t_shape}")
        s_dtype, t_dtype = getattr(s, "dtype", None), getattr(t, "dtype", None)
        if s_dtype is not None and t_dtype is not None and np.dtype(s_dtype) != np.dtype(t_dtype):
            raise CheckpointError(f"{where}: {path!r} is stored as {s_dtype}, the model expects {t_dtype}")


@dataclasses.dataclass
class Checkpointer:
    """A CheckpointManager for one stage's work directory (`<workdir>/checkpoints`)."""

    directory: str | os.PathLike
    max_to_keep: int | None = 2
    keep_period: int | None = None
    async_save: bool = True

    def __post_init__(self):
        self._pending: int | None = None  # the step whose async commit is in flight
        self.directory = Path(self.directory).absolute()
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=self.max_to_keep,
            keep_period=self.keep_period,
            create=True,
            enable_async_checkpointing=self.async_save,
        )
        self.manager = ocp.CheckpointManager(self.directory, options=opts, item_handlers=_item_handlers())

    # -------------------------------------------------------------- queries
    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def read_assets(self, step: int | None = None) -> dict | None:
        """The JSON assets of a committed step (None if it has none), without touching the arrays."""
        step = self.latest_step() if step is None else step
        if step is None or not (self.directory / str(step) / "assets").is_dir():
            return None
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore()))
        except Exception as e:  # noqa: BLE001 - re-raised with the path
            raise CheckpointError(f"cannot read the assets of {self.directory / str(step)}: {e}") from e
        return out["assets"]

    # -------------------------------------------------------------- save / restore
    def save(self, state: TrainState, *, data_iterator=None, assets: dict | None = None, force: bool = False) -> bool:
        step = int(jax.device_get(state.step))
        args = {"params": ocp.args.StandardSave(state.ema_params if state.ema_decay is not None else state.params)}
        ts = {"step": state.step, "opt_state": state.opt_state}
        if state.ema_decay is not None:
            ts["params"] = state.params
        args["train_state"] = ocp.args.StandardSave(ts)
        if data_iterator is not None:
            args["data"] = _grain_checkpoint().CheckpointSave(data_iterator)
        if assets is not None:
            args["assets"] = ocp.args.JsonSave(assets)
        # The previous step's background commit is waited for first (orbax would wait anyway), so that its failure
        # names its own step; for a full disk the error says so in one line (orbax chains several tracebacks).
        self.wait()
        try:
            saved = self.manager.save(step, args=ocp.args.Composite(**args), force=force)
        except Exception as e:  # noqa: BLE001 - re-raised with the path
            raise CheckpointError(f"saving step {step} in {self.directory} failed: {_short(e)}") from e
        self._pending = step if saved else None
        return saved

    def wait(self) -> None:
        try:
            self.manager.wait_until_finished()
        except Exception as e:  # noqa: BLE001 - re-raised with the path
            step = self._pending
            what = f"step {step}" if step is not None else "a checkpoint"
            raise CheckpointError(f"committing {what} in {self.directory} failed: {_short(e)}") from e
        self._pending = None

    def close(self) -> None:
        self.wait()
        self.manager.close()

    def restore(
        self,
        state_like: TrainState,
        state_sharding: TrainState | None = None,
        *,
        step: int | None = None,
        data_iterator=None,
    ) -> tuple[TrainState, dict | None]:
        """Restore onto the structure (and shardings) of `state_like`; returns (state, assets or None).

        `data_iterator`, if given, is moved to the saved position in place.
        """
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        where = self.directory / str(step)
        try:
            meta = self.manager.item_metadata(step)
        except Exception as e:  # noqa: BLE001 - re-raised with the path
            raise CheckpointError(f"cannot read the checkpoint metadata of {where}: {e}") from e
        present = {k for k in ITEMS if (where / k).is_dir()}
        if not {"params", "train_state"} <= present:
            raise CheckpointError(f"{where} lacks {sorted({'params', 'train_state'} - present)} (corrupt or foreign)")
        ema = state_like.ema_decay is not None
        sh = state_sharding
        p_target = _abstract(
            state_like.ema_params if ema else state_like.params,
            None if sh is None else (sh.ema_params if ema else sh.params),
        )
        ts_like = {"step": state_like.step, "opt_state": state_like.opt_state}
        ts_sh = None if sh is None else {"step": sh.step, "opt_state": sh.opt_state}
        if ema:
            ts_like["params"] = state_like.params
            ts_sh = None if sh is None else {**ts_sh, "params": sh.params}
        ts_target = _abstract(ts_like, ts_sh)
        check_compatible(meta["params"], p_target, f"{where}/params")
        check_compatible(meta["train_state"], ts_target, f"{where}/train_state")
        args = {"params": ocp.args.StandardRestore(p_target), "train_state": ocp.args.StandardRestore(ts_target)}
        if data_iterator is not None:
            if "data" not in present:
                raise CheckpointError(f"{where} has no data-iterator state to resume from")
            args["data"] = _grain_checkpoint().CheckpointRestore(data_iterator)
        if "assets" in present:
            args["assets"] = ocp.args.JsonRestore()
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(**args))
        except Exception as e:  # noqa: BLE001 - re-raised with the path
            raise CheckpointError(f"restoring {where} failed: {type(e).__name__}: {e}") from e
        ts = out["train_state"]
        state = state_like.replace(
            step=ts["step"],
            opt_state=ts["opt_state"],
            params=ts["params"] if ema else out["params"],
            ema_params=out["params"] if ema else None,
        )
        return state, (out["assets"] if "assets" in present else None)


def _resolve(path: str | os.PathLike, step: int | None) -> tuple[Path, int | None]:
    """(the `checkpoints` directory, the step named by the path or `step`) of a work dir / checkpoints dir / step."""
    path = Path(path).absolute()
    if (path / "checkpoints").is_dir():
        path = path / "checkpoints"
    if (path / "params").is_dir():
        step, path = int(path.name), path.parent
    if not path.is_dir():
        raise CheckpointError(f"checkpoint directory {path} does not exist")
    return path, step


def load_params(path: str | os.PathLike, step: int | None = None) -> tuple[Params, dict | None]:
    """The `params` item (as numpy) and the assets of a checkpoint, for the next stage's `init_from`.

    `path` is a checkpoint directory (`.../checkpoints`), one step of it (`.../checkpoints/<step>`) or a stage work
    directory containing `checkpoints/`.
    """
    path, step = _resolve(path, step)
    handlers = _item_handlers(ocp.PyTreeCheckpointHandler())
    mngr = ocp.CheckpointManager(path, item_handlers=handlers)
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise CheckpointError(f"no committed checkpoint in {path}")
    try:
        meta = mngr.item_metadata(step)
        tree = _metadata_tree(meta["params"])
        restore_args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
        args = {"params": ocp.args.PyTreeRestore(restore_args=restore_args)}
        if (path / str(step) / "assets").is_dir():
            args["assets"] = ocp.args.JsonRestore()
        out = mngr.restore(step, args=ocp.args.Composite(**args))
    except Exception as e:  # noqa: BLE001 - re-raised with the path
        raise CheckpointError(f"cannot load params from {path / str(step)}: {type(e).__name__}: {e}") from e
    finally:
        mngr.close()
    return out["params"], out.get("assets") if "assets" in args else None


def load_assets(path: str | os.PathLike, step: int | None = None) -> tuple[int, dict | None]:
    """(step, assets or None) of a checkpoint without reading its arrays (`path` as in `load_params`): what an
    evaluation needs to name the run it scores (config, training budget) cheaply."""
    path, step = _resolve(path, step)
    mngr = ocp.CheckpointManager(path, item_handlers={"assets": ocp.JsonCheckpointHandler()})
    try:
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no committed checkpoint in {path}")
        if not (path / str(step) / "assets").is_dir():
            return int(step), None
        out = mngr.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore()))
    except CheckpointError:
        raise
    except Exception as e:  # noqa: BLE001 - re-raised with the path
        raise CheckpointError(f"cannot read the assets of {path / str(step)}: {type(e).__name__}: {e}") from e
    finally:
        mngr.close()
    return int(step), out["assets"]
