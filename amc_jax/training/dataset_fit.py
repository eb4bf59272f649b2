"""Fit a training config to its dataset's robot before the run: the state layout, the wrench stream, the frame rate.

`fit_to_dataset(cfg)` (called by `amc_jax.train` right after the input checks, before the config is saved):

  layout   the robot spec's `StateLayout` (`amc_jax.data.robot_layout`: `data.robot`, the label sidecar's spec, the
           norm stats' layout) goes into `loss.state_dim` / `loss.arm_joints`, so L_cf's arm channels and the
           absent arm's masks follow the robot. The fields change only where the spec differs from the built-in
           16-D layout, so configs of built-in runs (and resumes of them) are unchanged.
  wrench   a dataset without the default wrench feature trains z_T and z_M with the force route off
           (`data.wrench_key=None`, zero windows, nothing valid); stages that need the wrench (B1, B2) and the
           force-token baseline raise `NoWrenchError`, naming the dataset.
  force    the force samples are 6 wrench + the robot's state: `data.wrench_channels` and `model.force_channels`
           follow the state width (every stage, so the force encoder's parameters keep one shape along the chain).
  fps      a dataset not at 30 Hz warns (`robot_layout.check_fps`: horizons count frames, the gate's speeds seconds).
"""

from __future__ import annotations

import dataclasses
import logging

from amc_jax.conventions import WRENCH_DIM
from amc_jax.conventions import StateLayout
from amc_jax.data import robot_layout
from amc_jax.data.loader import data_layout
from amc_jax.nn.routes import get_route

__all__ = ["fit_to_dataset"]

log = logging.getLogger(__name__)

WRENCH_STAGES = ("b1", "b2")  # stages whose objective reads the wrench


def fit_to_dataset(cfg):
    """`cfg` (a TrainConfig) with its robot-dependent fields taken from the dataset (see the module docstring)."""
    if cfg.data.fake:
        return cfg
    info = robot_layout.dataset_info(cfg.data.dataset)
    if info is None or not isinstance(info.get("features"), dict):
        return cfg  # unreadable metadata: the dataset reader names the file and the problem when the data opens
    features = info["features"]
    where = f"dataset {cfg.data.dataset}"
    robot_layout.check_fps(info, where)
    data = cfg.data
    if data.wrench_key == "observation.wrench" and data.wrench_key not in features:
        needs = cfg.stage in WRENCH_STAGES or get_route(cfg.route).force_token
        if needs:
            what = f"stage {cfg.stage}" if cfg.stage in WRENCH_STAGES else f"route {cfg.route!r} (its force token)"
            raise robot_layout.NoWrenchError(
                f"{what} needs a wrench stream, but {where} has no feature {data.wrench_key!r} (features: "
                f"{sorted(features)}); z_T and z_M train without one"
            )
        log.info("%s has no wrench stream: the force route is off (data.wrench_key=None)", where)
        data = dataclasses.replace(data, wrench_key=None)
    shape = (features.get(data.state_key) or {}).get("shape")
    if not shape:
        return dataclasses.replace(cfg, data=data)  # the data source reports the missing state feature
    layout = data_layout(data, int(shape[-1]))
    data, model = _fit_force_width(data, cfg.model, layout.state_dim)
    loss = cfg.loss
    if layout.state_dim != loss.state_dim:
        loss = dataclasses.replace(loss, state_dim=layout.state_dim)
    if layout.arm_joints != _width_guess(layout.state_dim):
        loss = dataclasses.replace(loss, arm_joints=layout.arm_joints)
    return dataclasses.replace(cfg, data=data, loss=loss, model=model)


def _fit_force_width(data, model, state_dim: int):
    """(data, model options) with the force samples' width 6 + `state_dim`: the data source appends the robot's state
    to each 120 Hz wrench sample, and the force encoder (`ModelOptions.force_channels`) reads as many channels. A
    wrench-only config (6) and the built-in width are left as they are, so built-in runs resume unchanged."""
    if data.wrench_channels <= WRENCH_DIM or data.wrench_channels == WRENCH_DIM + state_dim:
        return data, model
    width = WRENCH_DIM + state_dim
    log.info("force samples carry the %d-D state: data.wrench_channels and model.force_channels = %d", state_dim, width)
    return dataclasses.replace(data, wrench_channels=width), dataclasses.replace(model, force_channels=width)


def _width_guess(state_dim: int):
    """The arm columns `StateLayout(state_dim)` guesses (None where no guess fits the width)."""
    try:
        return StateLayout.from_dims(state_dim).arm_joints
    except ValueError:
        return None
