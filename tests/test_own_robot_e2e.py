"""Your own robot, end to end (issue 18): a dataset written by our LeRobot writer for a robot this project never
modelled, its FK labels, norm stats, z_T and z_M through `amc_jax.train`'s real entry, the steering protocol and one
served request, for

  * a single-arm 7-DoF Franka-Panda-like robot with an 8-D state [q(7), g] (role right: the left slot is absent) and a
    wrench stream (its force samples are 6 wrench + 8 state; B1 trains 2 updates from z_M, z_M is served force-on), and
  * an ALOHA-like bimanual robot: two 6-DoF ViperX-like arms facing each other (per-arm base frames), 14-D state,
    mirrored fingers, no wrench stream.

Both use the committed example specs (`examples/robots/`) and MJCF models written by
`tools/example_robot_models.py` (via `tests/kinematics/third_party.py`).
The README section "Using your own robot and data" is these commands. Tiny model, 2 updates per stage; `long`
(CI's second stage): the two take about 4 minutes on a 2-core CPU, nearly all of it compiling every stage's program.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from tests.kinematics.third_party import spec_path
from tests.kinematics.third_party import write_model

REPO = Path(__file__).resolve().parents[1]
T = 70  # frames per episode: a still start, then one joint ramps (the TCP moves), so holds and motions are labeled


def _trajectory(layout, moving: int, rate: float):
    """(T, S) states: every arm at the same start pose (its joints, in order), still for 20 frames, then column
    `moving` ramps at `rate` rad/frame."""
    pose = np.random.default_rng(0).uniform(-0.3, 0.3, 7)
    s = np.zeros((T, layout.state_dim), np.float32)
    for arm in layout.arms:
        dims = layout.joint_dims(arm)
        s[:, dims] = pose[: len(dims)]
        if layout.has_gripper(arm):
            s[:, layout.gripper_dim(arm)] = 0.5
    ramp = np.clip(np.arange(T) - 20, 0, None) * rate
    s[:, moving] += ramp.astype(np.float32)
    return s


CAMERAS = "data.camera_map={'base': 'observation.images.base'}"  # one camera; the wrist slots are absent


def _write_dataset(root: Path, layout, robot_type: str, moves: list[tuple[int, float]], wrench: bool = False) -> None:
    from amc_jax.lerobot import EpisodeData
    from amc_jax.lerobot import write_dataset

    eps = []
    for k, (col, rate) in enumerate(moves):
        s = _trajectory(layout, col, rate)
        a = np.concatenate([s[1:], s[-1:]])  # the next state is the joint target
        img = np.full((T, 32, 32, 3), 40 * k, np.uint8)
        frames = {"observation.state": s, "action": a, "observation.images.base": img}
        if wrench:  # 4 samples per frame at 120 Hz, [right, left] x 6 (an absent arm's slot stays zero)
            w = np.random.default_rng(k).normal(0, 1, (T, 4, 2, 6)).astype(np.float32)
            w[..., [not p for p in layout.present], :] = 0.0
            frames["observation.wrench"] = w
        subtasks = ["stay still"] * 20 + ["move the arm"] * (T - 20)
        eps.append(EpisodeData(frames=frames, task="move one joint", subtasks=subtasks))
    write_dataset(root, eps, fps=30, image_mode="png", robot_type=robot_type)


def _pipeline(tmp_path: Path, name: str, robot_type: str, moves, caplog, wrench: bool = False) -> dict:
    """The README's commands for one robot; returns what the checks below need."""
    from amc_jax import train
    from amc_jax.data import robot_layout
    from amc_jax.eval import cli as eval_cli
    from amc_jax.kinematics import RobotSpec
    from amc_jax.labels import cli as labels_cli
    from amc_jax.labels.sidecar import load_sidecar
    from amc_jax.serve.host import Session
    from amc_jax.serve.server import ServeConfig
    from amc_jax.serve.server import build
    from amc_jax.training import checkpoints as ck

    spec, model = spec_path(name), write_model(tmp_path, name)
    layout = RobotSpec.from_file(spec).layout()
    data = tmp_path / "data"
    _write_dataset(data, layout, robot_type, moves, wrench)

    # 1. FK labels with the robot's spec (the sidecar records the spec: every later step reads the layout from it)
    assert labels_cli.main(["--dataset", str(data), "--robot", str(spec), "--model", str(model), "--no-progress",
                            "--batch", "64"]) == 0  # fmt: skip
    side = load_sidecar(data / "amc_labels")
    # 2. norm stats (train split), in the spec's layout, without a wrench stream
    tool = _norm_stats_tool()
    tool.main(["--dataset", str(data), "--no-progress"])
    stats = json.loads((data / "amc_norm_stats.json").read_text())
    # 3. z_T then z_M, 2 updates each, through the training CLI
    common = ["--set", "log_interval=1", "--set", "progress=false", "--set", "tensorboard=false",
              "--set", "async_save=false"]  # fmt: skip
    zt, zm = tmp_path / "zt", tmp_path / "zm"
    with caplog.at_level(logging.INFO, logger="amc_jax"):
        assert (
            train.main(
                ["--config", f"configs/zt.py:tiny,dataset={data},steps=2,batch=8", "--workdir", str(zt), *common]
            )
            == 0
        )
    assert train.main(["--config", f"configs/zm.py:tiny,dataset={data},steps=2,batch=8", "--workdir", str(zm), *common,
                       "--set", f"init_from={zt}", "--set", CAMERAS]) == 0  # fmt: skip
    _, assets = ck.load_params(zm)
    b1_assets = None
    if wrench:  # the force route on this robot: B1 from z_M, its force samples 6 wrench + the robot's state
        b1 = tmp_path / "b1"
        assert train.main(["--config", f"configs/b1.py:tiny,dataset={data},steps=2,batch=8", "--workdir", str(b1),
                           *common, "--set", f"init_from={zm}"]) == 0  # fmt: skip
        _, b1_assets = ck.load_params(b1)
    # 4. the steering protocol on the z_M checkpoint (robot FK from the sidecar's spec)
    out = tmp_path / "steering"
    small = ["steering.num_clusters=2", "steering.min_support=1", "steering.states_per_cluster=1",
             "steering.max_states=1", "num_steps=2", "xla_opt_level=0"]  # fmt: skip
    ecfg = eval_cli.apply_overrides(eval_cli.EvalConfig(), small)
    steer = eval_cli.run("steering", str(zm), str(data), str(out), ecfg)
    # 5. one request through the serving session (the server's own build from the checkpoint directory)
    sp, backend, st, tok = build(str(zm), ServeConfig(num_steps=2, xla_opt_level=0))
    state = np.asarray(_first_state(data), np.float32)
    reply = Session(sp, backend, st, tok).handle(
        {"prompt": "move the arm", sp.state_key: state, **{k: np.zeros((32, 32, 3), np.uint8) for k, _ in sp.cameras}}
    )
    return {"layout": layout, "side": side, "stats": stats, "assets": assets, "steer": steer, "spec": sp,
            "reply": reply, "state": state, "log": caplog.text, "fitted": robot_layout,
            "b1_assets": b1_assets}  # fmt: skip


def _norm_stats_tool():
    import importlib.util

    spec = importlib.util.spec_from_file_location("compute_norm_stats", REPO / "tools" / "compute_norm_stats.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _first_state(data: Path) -> np.ndarray:
    from amc_jax.lerobot import LeRobotDataset

    return np.asarray(LeRobotDataset(data, image_keys=[]).column("observation.state")[30])


def _check_common(r: dict, present: tuple[bool, bool], wrench: bool = False) -> None:
    lay = r["layout"]
    assert lay.present == present
    # the norm stats and the checkpoint carry the spec's layout, and the run's loss config its arm columns
    assert r["stats"]["meta"]["layout"] == lay.to_dict()
    cfg = r["assets"]["config"]
    if wrench:  # every stage's force samples and force encoder take 6 wrench + the robot's state
        assert cfg["data"]["wrench_key"] == "observation.wrench"
        for c in (cfg, r["b1_assets"]["config"]):
            assert c["data"]["wrench_channels"] == c["model"]["force_channels"] == 6 + lay.state_dim
    else:
        assert "wrench" not in r["stats"]["norm_stats"]  # no wrench stream: no wrench stats, nothing to set
        assert cfg["data"]["wrench_key"] is None  # the force route is off
    assert cfg["loss"]["state_dim"] == lay.state_dim
    # an absent arm is never labeled (kind 0) and never steered
    for slot, p in enumerate(present):
        kinds = r["side"]["label_kind"][:, slot]
        assert (kinds > 0).any() if p else (kinds == 0).all()
    assert all(rec["arm"] in lay.arms for rec in r["steer"]["records"])
    # the served chunk: absolute joint targets in the dataset's own state layout, anchored at the sent state
    acts = r["reply"]["actions"]
    assert acts.shape == (50, lay.state_dim) and np.isfinite(acts).all()
    assert r["spec"].state_dim == lay.state_dim and r["spec"].use_force == wrench
    if wrench:  # served with the force route on: the session's force samples are 6 wrench + this robot's state
        assert r["spec"].channels == 6 + lay.state_dim


@pytest.mark.long
def test_single_arm_panda_end_to_end(tmp_path, caplog):
    lay_cols = 8
    # joint 2 (shoulder) and joint 4 (elbow) ramps move the hand; joint 1 yaws it
    r = _pipeline(tmp_path, "panda", "panda_like", [(1, 0.01), (3, -0.01), (0, 0.012)], caplog, wrench=True)
    _check_common(r, (True, False), wrench=True)
    assert r["layout"].state_dim == lay_cols
    # a 7-D arm in an 8-D state is not the width guess (two 3-DoF arms): the loss got the spec's columns
    assert r["assets"]["config"]["loss"]["arm_joints"] == [list(range(7)), []]


@pytest.mark.long
def test_bimanual_aloha_14d_no_wrench_end_to_end(tmp_path, caplog):
    # both waists turn +: in each arm's own base frame the TCP moves the same way, although the arms face each other
    r = _pipeline(tmp_path, "aloha", "aloha_like", [(0, 0.01), (7, 0.01), (1, 0.01)], caplog)
    _check_common(r, (True, True))
    assert r["layout"].state_dim == 14
    assert "no wrench stream" in r["log"]
    # the same waist motion of either arm from the same pose: the same labels and displacement in its own frame
    disp, kind = r["side"]["displacement"], r["side"]["label_kind"]
    left_ep0, right_ep1 = slice(0, T), slice(T, 2 * T)
    assert np.abs(disp[left_ep0, 1]).max() > 0.01  # it moved
    np.testing.assert_allclose(disp[left_ep0, 1], disp[right_ep1, 0], atol=2e-5)
    np.testing.assert_array_equal(kind[left_ep0, 1], kind[right_ep1, 0])
