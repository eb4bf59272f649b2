"""What a training run checks before any data or model work: its inputs exist, and a resume keeps the run's config.

`check_inputs(cfg)`: the dataset (a LeRobot root), its norm stats, the tokenizer, a label sidecar given by path,
`init_from`, `openpi_params` and `robot_xml` exist, in that order (so a missing dataset is reported as such, not as
missing norm stats), and the data config's image size and prompt length match the model variant.

`check_resume(cfg, workdir, allow_change)`: when `workdir/checkpoints` holds a committed step, its stored config
(the checkpoint's `config` asset, else `workdir/config.json`) is compared with `cfg`. A difference in a field that
changes the run (batch, steps, schedule, model, data conventions, losses, seed ...) raises `ConfigChangeError` naming
every difference, unless `allow_change`; the fields in `RUN_NEUTRAL` (logging, saving, performance, process layout,
file locations) may change freely. The dataset must be the one the run was trained on: the checkpoint's
`dataset_fingerprint` asset (`amc_jax.lerobot.fingerprint`) against the dataset's now; a change (episodes, frames,
content hash) raises `ConfigChangeError` naming it, with the same override. A checkpoint from before fingerprints is
accepted with a warning. The stored step is the newest intact one (`Checkpointer.newest_good_step`).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

from amc_jax.config import CONFIG_FILENAME
from amc_jax.config import ConfigError
from amc_jax.config import config_from_dict
from amc_jax.config import config_to_dict
from amc_jax.lerobot import fingerprint as fp_lib
from amc_jax.training import checkpoints as ckpt_lib

__all__ = ["ConfigChangeError", "RUN_NEUTRAL", "check_inputs", "check_resume", "config_differences"]

log = logging.getLogger(__name__)

# Fields whose change does not change what a resumed run computes.
RUN_NEUTRAL = frozenset(
    {
        "name", "progress", "tensorboard", "log_interval", "save_interval", "keep_checkpoints", "async_save",
        "xla_opt_level", "min_fsdp_bytes", "fsdp", "distributed", "coordinator_address", "num_processes",
        "process_id", "init_from", "openpi_params", "robot_xml",  # init_* are not read on resume
        "data.dataset", "data.norm_stats", "data.labels", "data.tokenizer",  # locations (the dataset may move)
        "data.num_workers", "data.worker_buffer_size", "data.read_threads", "data.read_buffer",
        "model.remat_policy",  # what the backward pass recomputes: memory and speed, not values
    }
)  # fmt: skip
SHOWN = 8  # differences spelled out in the error


class ConfigChangeError(ConfigError):
    """Resuming would continue a run under a different config."""


def _remote(path: str) -> bool:
    return "://" in str(path)


def check_inputs(cfg) -> None:
    """Raise FileNotFoundError for the first missing input, ConfigError for a data size the model cannot take."""
    from amc_jax.nn.config import get_variant

    d = cfg.data
    if not d.fake:
        root = Path(d.dataset)
        if not root.is_dir():
            raise FileNotFoundError(f"data.dataset {root} does not exist")
        if not (root / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"data.dataset {root} is not a LeRobot dataset (meta/info.json is missing)")
        stats = Path(d.norm_stats_path)
        if not (stats.is_file() or (stats.is_dir() and (stats / "amc_norm_stats.json").is_file())):
            raise FileNotFoundError(
                f"no norm stats at {stats}; run `python tools/compute_norm_stats.py --dataset {root}` first "
                "(or set data.norm_stats)"
            )
        if d.labels not in (None, "auto") and not Path(d.labels).is_dir():
            raise FileNotFoundError(f"data.labels {d.labels} does not exist (write it with python -m amc_jax.labels)")
    if d.tokenizer is not None and not Path(d.tokenizer).is_file():
        raise FileNotFoundError(f"data.tokenizer {d.tokenizer} does not exist")
    for key in ("init_from", "openpi_params", "robot_xml"):
        p = getattr(cfg, key)
        if p and not _remote(p) and not Path(p).exists():
            raise FileNotFoundError(f"{key} {p} does not exist")
    try:
        mc = get_variant(cfg.model_variant)
    except KeyError as e:  # a usage error (exit 2), named by its key
        raise ConfigError(f"model_variant: {e.args[0]}") from None
    import jax

    if cfg.fsdp > 1 and not cfg.distributed and jax.device_count() % cfg.fsdp:
        raise ConfigError(f"fsdp: {cfg.fsdp} does not divide the {jax.device_count()} devices ({jax.devices()[0]})")
    if d.vision and tuple(d.image_size) != (mc.image_size, mc.image_size):
        raise ConfigError(
            f"data.image_size {tuple(d.image_size)} differs from model {cfg.model_variant!r}'s "
            f"{(mc.image_size, mc.image_size)}"
        )
    if d.max_token_len != mc.max_token_len:
        raise ConfigError(
            f"data.max_token_len {d.max_token_len} differs from model {cfg.model_variant!r}'s {mc.max_token_len}"
        )


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _normalized(cls: type, stored: dict) -> dict:
    """The stored config with today's defaults filled in (a key added since then is not a difference)."""
    try:
        return config_to_dict(config_from_dict(cls, stored))
    except ConfigError:  # a config from another version: compare what is there
        return stored


def config_differences(cfg, stored: dict) -> dict[str, tuple[Any, Any]]:
    """{dotted key: (stored value, new value)} over the fields that differ and change the run."""
    old = _flatten(_normalized(type(cfg), stored))
    new = _flatten(config_to_dict(cfg))
    keys = [k for k in dict.fromkeys([*old, *new]) if k not in RUN_NEUTRAL]
    return {k: (old.get(k), new.get(k)) for k in keys if not _same(old.get(k), new.get(k))}


def _same(a: Any, b: Any) -> bool:
    """Equal, with floats equal to rounding: `lr / 10` and the literal it rounds to (3e-3 / 10 vs 3e-4) are one run."""
    numbers = [isinstance(x, int | float) and not isinstance(x, bool) for x in (a, b)]
    if all(numbers) and (isinstance(a, float) or isinstance(b, float)):
        return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=0.0)
    return a == b


def stored_assets(workdir: Path) -> tuple[int, dict | None] | None:
    """(newest intact committed step, its assets or None) of a work directory, or None when it holds no checkpoint."""
    if not (Path(workdir) / "checkpoints").is_dir():
        return None
    ck = ckpt_lib.Checkpointer(Path(workdir) / "checkpoints", async_save=False)
    try:
        step = ck.newest_good_step(report=False)  # the loop reports (and sets aside) a corrupt newer step
        if step is None:
            return None
        return step, ck.read_assets(step)
    finally:
        ck.close()


def stored_config(workdir: Path, found: tuple[int, dict | None] | None = None) -> tuple[int, dict | None] | None:
    """(latest committed step, its config) of a work directory, or None when it holds no checkpoint."""
    found = stored_assets(workdir) if found is None else found
    if found is None:
        return None
    step, assets = found
    if assets and isinstance(assets.get("config"), dict):
        return step, assets["config"]
    path = Path(workdir) / CONFIG_FILENAME
    if path.is_file():
        try:
            return step, json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path} is not valid JSON ({e}); delete it or pass --allow-config-change") from e
    return step, None


def check_dataset(fingerprint: dict | None, workdir: str | Path, step: int, assets: dict | None,
                  allow_change: bool = False) -> list[str]:  # fmt: skip
    """Refuse (ConfigChangeError) to resume a run on a dataset other than its checkpoint's; returns the changes."""
    if fingerprint is None or assets is None:
        return []
    recorded = assets.get(fp_lib.FINGERPRINT_KEY)
    if recorded is None:
        fp_lib.warn_unrecorded(f"checkpoint step {step} of {workdir}")
        return []
    changes = fp_lib.differences(recorded, fingerprint)
    if not changes:
        return []
    what = "; ".join(changes)
    if not allow_change:
        raise ConfigChangeError(
            f"{workdir} holds a run at step {step} trained on other data than data.dataset now ({what}): resuming "
            "would continue on a changed dataset: pass --allow-config-change to continue on it, or choose another "
            "--workdir"
        )
    log.warning("resuming %s at step %d on a changed dataset (--allow-config-change): %s", workdir, step, what)
    return changes


def check_resume(
    cfg, workdir: str | Path, allow_change: bool = False, *, fingerprint: dict | None = None
) -> dict[str, tuple[Any, Any]]:
    """Refuse (ConfigChangeError) to resume `workdir` under a config that changes the run, or (given the dataset's
    `fingerprint`) on other data; returns the differences (empty when there is nothing to resume or nothing changed;
    a dataset change appears under the key "dataset")."""
    assets = stored_assets(Path(workdir))
    if assets is None:
        return {}
    data_changes = check_dataset(fingerprint, workdir, assets[0], assets[1], allow_change)
    found = stored_config(Path(workdir), assets)
    if found is None or found[1] is None:
        return {"dataset": (None, data_changes)} if data_changes else {}
    step, stored = found
    diff = config_differences(cfg, stored)
    extra = {"dataset": (None, data_changes)} if data_changes else {}
    if not diff:
        return extra
    items = [f"{k}: {old!r} -> {new!r}" for k, (old, new) in diff.items()]
    shown = "; ".join(items[:SHOWN]) + (f"; and {len(items) - SHOWN} more" if len(items) > SHOWN else "")
    if not allow_change:
        raise ConfigChangeError(
            f"{workdir} holds a run at step {step} started with a different config ({shown}); resuming would change "
            "the run: pass --allow-config-change to continue under the new config, or choose another --workdir"
        )
    log.warning("resuming %s at step %d under a changed config (--allow-config-change): %s", workdir, step, shown)
    return {**diff, **extra}
