"""Orbax checkpoints of a training stage: params, train state, data-iterator position and assets.

Layout: `<dir>/<step>/{params, train_state, data, assets}` (openpi-like). `params` holds the parameters used for
inference and as the next stage's `init_from` (the EMA if enabled, else the raw params); `train_state` holds the step
and the optimizer state, plus the raw params when EMA is on. `data` is the grain iterator state (resume continues at
the next batch), `assets` a JSON dict (norm stats, config, robot model hash).

Atomicity: orbax writes each step into a temporary directory and renames it on commit, so a save interrupted by a
kill leaves a `*.orbax-checkpoint-tmp-*` directory that `all_steps()` / `latest_step()` ignore. Restoring checks the
stored shapes and dtypes against the target first and names the first mismatching path; any other restore failure
is re-raised with the checkpoint path.

Integrity: once a step is committed (after orbax finalized it, so never for a half-written step), `MANIFEST`
(`<step>/amc_checksums.json`, written atomically) records the size and sha256 of every file of the step. Resume,
`load_params` (init_from, eval, serve, export) verify it first: a corrupt step names its first bad file in one line.
Resume falls back to the newest good step and sets the corrupt newer ones aside (moved, not deleted, to
`<checkpoints>.corrupt/<step>`: orbax would otherwise refuse to save those steps again); a step without a manifest
(written before manifests, or killed between the commit and the manifest) is accepted with one warning. Cost: the
manifest reads each file once at commit and once per load (sha256 on a thread per file, about 1 GB/s per core).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import errno
import hashlib
import json
import logging
import os
import shutil
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from amc_jax.paths import flatten
from amc_jax.training.state import TrainState
from amc_jax.typing import Params
from amc_jax.typing import PyTree

__all__ = ["CheckpointError", "Checkpointer", "MANIFEST", "load_assets", "load_params", "verify_step", "write_manifest"]

log = logging.getLogger(__name__)

ITEMS = ("params", "train_state", "data", "assets")
MANIFEST = "amc_checksums.json"
MANIFEST_VERSION = 1
_verified: dict[tuple, str | None] = {}  # (step dir, file stats) -> problem or None: a step is hashed once per process
_unverified_warned: set[str] = set()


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


# ------------------------------------------------------------------ integrity
def _step_files(step_dir: Path) -> list[Path]:
    return sorted(p for p in step_dir.rglob("*") if p.is_file() and p.name != MANIFEST and ".tmp" not in p.name)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()


def _hash_all(paths: list[Path]) -> list[str]:
    with concurrent.futures.ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
        return list(ex.map(_sha256, paths))


def write_manifest(step_dir: str | os.PathLike) -> Path:
    """Write `<step_dir>/MANIFEST`: size and sha256 of every file of a committed step (atomic: temp file, rename)."""
    step_dir = Path(step_dir)
    files = _step_files(step_dir)
    digests = _hash_all(files)
    entries = {str(p.relative_to(step_dir)): {"size": p.stat().st_size, "sha256": d} for p, d in zip(files, digests)}
    out = step_dir / MANIFEST
    tmp = step_dir / (MANIFEST + ".tmp")
    with open(tmp, "w") as f:
        json.dump({"version": MANIFEST_VERSION, "algorithm": "sha256", "files": entries}, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, out)
    return out


def verify_step(step_dir: str | os.PathLike) -> str | None:
    """None if every file of the step matches its manifest (or the step has none: warned once), else the first
    problem in words, naming the file."""
    step_dir = Path(step_dir)
    man = step_dir / MANIFEST
    if not man.is_file():
        if str(step_dir) not in _unverified_warned:
            _unverified_warned.add(str(step_dir))
            log.warning("%s has no checksum manifest (written before manifests, or killed right after its commit): "
                        "loaded unverified", step_dir)  # fmt: skip
        return None
    try:
        entries = json.loads(man.read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"{man} is unreadable ({type(e).__name__}: {e})"
    paths = [step_dir / rel for rel in entries]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        return f"{missing[0]} is missing"
    key = (str(step_dir), tuple((str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in [man, *paths]))
    if key in _verified:
        return _verified[key]
    problem = None
    for p, e in zip(paths, entries.values()):
        if p.stat().st_size != e["size"]:
            problem = f"{p} is {p.stat().st_size} bytes, its manifest says {e['size']}"
            break
    if problem is None:
        for p, d, e in zip(paths, _hash_all(paths), entries.values()):
            if d != e["sha256"]:
                problem = f"{p} does not match its checksum (bit rot or an overwrite)"
                break
    _verified[key] = problem
    return problem


class _HeldLibraryErrors(logging.Filter):
    """While a save is in flight, other libraries' ERROR records (orbax logs through absl from its background commit
    thread and from `wait_until_finished`; asyncio) are held, not printed: a failed commit is re-raised in the main
    thread as one CheckpointError, which the command reports in one line (a full disk used to add 2-4 absl ERROR
    lines and an asyncio traceback). When the commit succeeds, or with --debug (amc_jax at DEBUG), they are printed
    after all. On the root logger's handlers, where every library's records end up (`entry.setup_logging`)."""

    def __init__(self):
        super().__init__()
        self.records: list[logging.LogRecord] = []
        self.handlers: list[logging.Handler] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR and not record.name.startswith("amc_jax"):
            if not any(r is record for r in self.records):  # one record reaches every root handler
                self.records.append(record)
            return False
        return True

    def hold(self) -> None:
        if not self.handlers:
            self.handlers = list(logging.getLogger().handlers)
            for h in self.handlers:
                h.addFilter(self)

    def release(self, failed: bool) -> None:
        for h in self.handlers:
            h.removeFilter(self)
        self.handlers, records, self.records = [], self.records, []
        if failed and not logging.getLogger("amc_jax").isEnabledFor(logging.DEBUG):
            return  # the failure is reported by the CheckpointError
        for r in records:
            logging.getLogger(r.name).handle(r)


@dataclasses.dataclass
class Checkpointer:
    """A CheckpointManager for one stage's work directory (`<workdir>/checkpoints`)."""

    directory: str | os.PathLike
    max_to_keep: int | None = 2
    keep_period: int | None = None
    async_save: bool = True

    def __post_init__(self):
        self._pending: int | None = None  # the step whose async commit is in flight
        self._held = _HeldLibraryErrors()  # library error logs of the save in flight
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

    def verify(self, step: int) -> str | None:
        """`verify_step` of one committed step: None when intact, else the problem naming the file."""
        return verify_step(self.directory / str(step))

    def newest_good_step(self, *, set_aside: bool = False, report: bool = True) -> int | None:
        """The newest step whose files match their manifest (None when there is no step).

        Newer corrupt steps are reported in one warning line each (unless not `report`); with `set_aside` they are
        moved to `<checkpoints>.corrupt/<step>` (kept for inspection) so that the run can save those steps again.
        Raises CheckpointError when steps exist but none is intact."""
        bad = []
        for step in sorted(self.all_steps(), reverse=True):
            problem = self.verify(step)
            if problem is None:
                break
            bad.append((step, problem))
        else:
            if bad:
                raise CheckpointError(
                    f"every checkpoint in {self.directory} is corrupt (newest: step {bad[0][0]}: {bad[0][1]}); "
                    "nothing to resume from: restore a copy, or move the directory away to start afresh"
                )
            return None
        good = step
        for step, problem in bad:
            if set_aside:
                dest = self._set_aside(step)
                log.warning("checkpoint step %d is corrupt: %s; resuming from step %d instead (the bad step is kept "
                            "in %s)", step, problem, good, dest)  # fmt: skip
            elif report:
                log.warning("checkpoint step %d is corrupt: %s; the newest good step is %d", step, problem, good)
        if bad and set_aside:
            self.manager.reload()
        return good

    def _set_aside(self, step: int) -> Path:
        dest_root = self.directory.parent / (self.directory.name + ".corrupt")
        dest_root.mkdir(parents=True, exist_ok=True)
        dest, i = dest_root / str(step), 1
        while dest.exists():
            dest, i = dest_root / f"{step}.{i}", i + 1
        shutil.move(str(self.directory / str(step)), str(dest))
        return dest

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
        self._held.hold()
        try:
            saved = self.manager.save(step, args=ocp.args.Composite(**args), force=force)
        except Exception as e:  # noqa: BLE001 - re-raised with the path
            self._held.release(failed=True)
            raise CheckpointError(f"saving step {step} in {self.directory} failed: {_short(e)}") from e
        self._pending = step if saved else None
        if not saved:
            self._held.release(failed=False)
        if saved and not self.async_save:
            self.wait()  # a synchronous save is committed: seal it now
        return saved

    def wait(self) -> None:
        try:
            self.manager.wait_until_finished()
        except Exception as e:  # noqa: BLE001 - re-raised with the path
            self._held.release(failed=True)
            step = self._pending
            what = f"step {step}" if step is not None else "a checkpoint"
            raise CheckpointError(f"committing {what} in {self.directory} failed: {_short(e)}") from e
        self._held.release(failed=False)
        step, self._pending = self._pending, None
        if step is not None and jax.process_index() == 0 and (self.directory / str(step)).is_dir():
            try:
                write_manifest(self.directory / str(step))
            except OSError as e:
                raise CheckpointError(f"writing the checksum manifest of step {step} in {self.directory} failed: "
                                      f"{_short(e)}") from e  # fmt: skip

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
        problem = self.verify(step)
        if problem is not None:
            raise CheckpointError(f"checkpoint {where} is corrupt: {problem}")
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
        mngr.close()
        raise CheckpointError(f"no committed checkpoint in {path}")
    problem = verify_step(path / str(step))
    if problem is not None:
        mngr.close()
        raise CheckpointError(f"checkpoint {path / str(step)} is corrupt: {problem}")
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
