"""Which robot a dataset was recorded with: its state layout, its wrench stream and its frame rate, decided once.

The state layout (`amc_jax.conventions.StateLayout`: where each arm's joints and gripper sit in the dataset's state
and action vectors) comes from the robot spec (`amc_jax.kinematics.RobotSpec.layout()`), looked up in this order:

  1. `robot` given (`DataConfig.robot`, `--robot` of the CLIs): "builtin" or a spec file (.json / .py);
  2. the label sidecar's meta (`python -m amc_jax.labels --robot SPEC` records the spec it labeled with);
  3. the norm stats' meta (`tools/compute_norm_stats.py` records the layout it used; checkpoints carry it);
  4. none of them: the built-in robot's 16-D layout when the state is 16 wide, else the old width guess (two equal
     arms with grippers, [q_L, g_L, q_R, g_R]) with a warning that says how to give the spec.

A layout whose width differs from the dataset's state is an error naming `state_columns`.

The robot's joint limits (`resolve_robot`: the spec's model) come from `robot` given, else the label sidecar's
`--robot SPEC --model M`; the data checks (`amc_jax.data.validate`) hold every joint column to them.

Frame rate: the recipes are written for 30 Hz (`conventions.CONTROL_HZ`). The rule is: horizons, RTC offsets and
windows are counted in FRAMES (the model's 50-step horizon, offsets 0..40), and the label gate's speeds are per
SECOND (its block scores use the dataset's fps, `amc_jax.labels`). So at fps f the horizon covers 50 / f seconds;
`check_fps` warns when f is not 30.

Wrench: a dataset without the wrench feature trains z_T and z_M with the force route off (zero windows, nothing
valid); a stage that needs the wrench (B1's future samples, B2's force adaptation) raises `NoWrenchError`.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path

from amc_jax.conventions import CONTROL_HZ
from amc_jax.conventions import STATE_DIM
from amc_jax.conventions import StateLayout

__all__ = [
    "NoWrenchError",
    "check_fps",
    "dataset_info",
    "layout_from_stats",
    "resolve_layout",
    "resolve_robot",
    "spec_layout",
]

log = logging.getLogger(__name__)

LAYOUT_META_KEY = "layout"  # NormStats.meta key holding StateLayout.to_dict()


class NoWrenchError(ValueError):
    """A stage that needs a wrench stream was given a dataset without one."""


def dataset_info(root: str | os.PathLike) -> dict | None:
    """`meta/info.json` of a LeRobot dataset (None when it cannot be read: the reader reports that properly)."""
    try:
        info = json.loads((Path(root) / "meta" / "info.json").read_text())
    except (OSError, ValueError):
        return None
    return info if isinstance(info, dict) else None


def spec_layout(robot: str) -> StateLayout:
    """The layout of "builtin" or a robot spec file (no model needed: the layout is names and columns only)."""
    from amc_jax.kinematics.builtin import builtin_spec
    from amc_jax.kinematics.spec import load_spec_and_model

    if robot == "builtin":
        return builtin_spec().layout()
    return load_spec_and_model(robot)[0].layout()


def resolve_robot(robot: str | None = None, labels_dir: str | os.PathLike | None = None):
    """(Robot, what it is) whose joint limits bound the dataset's state, or None where no model can be had.

    `robot` given: "builtin" or a spec file that names its model (`"model": "path.xml"`); else the label sidecar's
    robot (`python -m amc_jax.labels --robot SPEC --model M` records both paths), except the built-in one, which
    `validate` already knows by the dataset's `robot_type`. A model that cannot be loaded gives None (logged): the
    check is then the norm stats' range rule."""
    from amc_jax.kinematics import Robot

    arg, model, origin = robot, None, f"robot {robot!r}"
    if arg is None and labels_dir is not None and (Path(labels_dir) / "meta.json").is_file():
        try:
            meta = json.loads((Path(labels_dir) / "meta.json").read_text()).get("robot") or {}
        except (OSError, ValueError):
            return None
        arg, model, origin = meta.get("arg"), meta.get("model"), f"the label sidecar's robot {meta.get('arg')!r}"
        if arg in (None, "builtin") and model is None:
            return None
    if arg is None:
        return None
    try:
        if arg != "builtin" and model is None:
            from amc_jax.kinematics.spec import load_spec_and_model

            if load_spec_and_model(arg)[1] is None:  # a spec without its model: layout only
                return None
        return Robot.from_spec_arg(arg, model=model), origin
    except (OSError, ValueError) as e:
        log.info("%s: no joint limits (%s)", origin, e)
        return None


def _sidecar_layout(labels_dir: str | os.PathLike | None) -> StateLayout | None:
    if labels_dir is None:
        return None
    meta = Path(labels_dir) / "meta.json"
    if not meta.is_file():
        return None
    spec = (json.loads(meta.read_text()).get("robot") or {}).get("spec")
    if spec is None:
        return None
    from amc_jax.kinematics.spec import RobotSpec

    return RobotSpec.from_dict(dict(spec)).layout()


def layout_from_stats(stats) -> StateLayout | None:
    """The layout recorded in a `NormStats`' meta (None for stats written before layouts were recorded)."""
    d = (getattr(stats, "meta", None) or {}).get(LAYOUT_META_KEY)
    return None if d is None else StateLayout.from_dict(d)


def resolve_layout(
    state_dim: int,
    *,
    robot: str | None = None,
    labels_dir: str | os.PathLike | None = None,
    stats=None,
    where: str = "the dataset",
) -> StateLayout:
    """The dataset's state layout (see the module docstring for the order), checked against its state width."""
    origin, layout = None, None
    for name, get in (
        (f"robot {robot!r}", lambda: spec_layout(robot) if robot else None),
        (f"the label sidecar {labels_dir}", lambda: _sidecar_layout(labels_dir)),
        ("the norm stats", lambda: layout_from_stats(stats)),
    ):
        layout = get()
        if layout is not None:
            origin = name
            break
    if layout is None:
        if state_dim == STATE_DIM:
            return StateLayout.builtin()
        layout = StateLayout.from_dims(state_dim)  # raises for an odd width: no guess fits
        log.warning(
            "%s: no robot spec (data.robot, a label sidecar written with --robot, or norm stats with a layout): "
            "guessing two %d-DoF arms with grippers [q_L, g_L, q_R, g_R] from the state width %d; give the spec "
            "(examples/robots/) if that is not your robot",
            where, layout.joints_per_arm, state_dim,
        )  # fmt: skip
        return layout
    if layout.state_dim != state_dim:
        raise ValueError(
            f"{where}: the state is {state_dim} wide, but the robot spec from {origin} lays out {layout.state_dim} "
            f"columns (state_columns {list(layout.names) if layout.names else '[q_L, g_L, q_R, g_R]'}): give one "
            "state_columns entry per dataset column (null for a column the robot does not use)"
        )
    return layout


def check_fps(info: Mapping, where: str) -> float | None:
    """The dataset's fps; warns when it is not the 30 Hz the recipes assume (see the module docstring's rule)."""
    fps = info.get("fps")
    if fps is None:
        return None
    fps = float(fps)
    if fps != CONTROL_HZ:
        log.warning(
            "%s records %g fps, not the %d Hz the recipes assume: horizons and RTC offsets count frames, so the "
            "50-step horizon covers %.2f s (not %.2f s); the label gate's speeds are per second at %g fps",
            where, fps, CONTROL_HZ, 50 / fps, 50 / CONTROL_HZ, fps,
        )  # fmt: skip
    return fps
