"""The imitation check (issue 16, item 0): a policy trained on a few simulated episodes reproduces them.

Fast tests check the metrics of `amc_jax.eval.imitation` against hand computations and MuJoCo FK. The slow test
records two atomic episodes (32x32 PNG frames), trains the tiny AMC policy's z_M stage on them with the tiny config
of `configs/zm.py` (its 3e-3 schedule over 1000 updates; no final phases: the episodes carry no labels), then
samples its training frames with their own prompts and the protocol noise and requires the chunks to follow the
demonstrations: TCP RMS (MuJoCo FK of the predicted joints) under 10 mm, chunk-to-noise correlation under 0.1, TCP
step under 2x the demonstration's.

Before issue 16 the chunks stayed mostly noise, for two reasons (experiments/imitation/README.md): the flow loss
skipped the 16 padded action channels and the steps padded past the episode end, so at sampling those inputs
drifted off the noise path and dragged the real channels with them (`amc_jax.training.losses._flow_mask`); and the
tiny action expert was 32 wide, as wide as the actions it denoises (TCP RMS 72 mm, correlation 0.30 at 600 updates;
at width 128, 1000 updates: 5.0 mm, 0.01).
"""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.eval import imitation
from amc_jax.typing import unchecked

FAST = {"xla_backend_optimization_level": 0}


class LineRobot:
    """A stand-in robot: the TCP of each arm is its first joint value along x (state layout [q_L, g_L, q_R, g_R])."""

    def qpos_from_state(self, states):
        return np.asarray(states)

    def fk_numpy(self, q):
        pos = np.zeros(q.shape[:-1] + (2, 3))
        pos[..., 0, 0], pos[..., 1, 0] = q[..., 8], q[..., 0]  # [right, left]
        return pos, np.broadcast_to(np.eye(3), pos.shape + (3,))


def test_tcp_metrics_by_hand():
    h = 4
    start = np.zeros((1, 16))
    demo = np.zeros((1, h, 16))
    demo[0, :, 8] = [0.01, 0.02, 0.03, 0.04]  # right arm moves 10 mm per step; left arm still
    pred = demo.copy()
    pred[0, :, 8] += [0.0, 0.004, -0.004, 0.0]
    valid = np.array([[True, True, True, False]])
    p_demo = imitation.tcp_paths(LineRobot(), start, demo)
    p_pred = imitation.tcp_paths(LineRobot(), start, pred)
    assert p_demo.shape == (1, h + 1, 2, 3)
    np.testing.assert_allclose(imitation.tcp_steps(p_demo, valid), [[0.01, 0.0]])
    np.testing.assert_allclose(imitation.tcp_steps(p_pred, valid), [[(0.01 + 0.014 + 0.002) / 3, 0.0]])
    np.testing.assert_allclose(imitation.tcp_rms(p_pred, p_demo, valid), [[np.sqrt(2 * 0.004**2 / 3), 0.0]])
    records = {
        "step_pred_mm": 1e3 * imitation.tcp_steps(p_pred, valid),
        "step_demo_mm": 1e3 * imitation.tcp_steps(p_demo, valid),
        "rms_mm": 1e3 * imitation.tcp_rms(p_pred, p_demo, valid),
        "demo_path_mm": np.array([[30.0, 0.0]]),
        "noise_corr": 0.5,
    }
    s = imitation.summarize(records)
    assert s["moving_arms"] == 1 and s["tcp_step_demo_mm"] == pytest.approx(10.0)
    assert s["tcp_rms_mm"] == pytest.approx(np.sqrt(np.mean(records["rms_mm"] ** 2)))
    assert "corr(chunk, noise) 0.50" in imitation.format_summary(s)


def test_tcp_paths_match_mujoco_fk():
    from amc_jax.kinematics import Robot

    robot = Robot.builtin()
    rng = np.random.default_rng(0)
    start = rng.uniform(-0.3, 0.3, (2, 16))
    chunk = start[:, None] + rng.uniform(-0.05, 0.05, (2, 3, 16))
    paths = imitation.tcp_paths(robot, start, chunk)
    want, _ = robot.fk_numpy(np.asarray(robot.qpos_from_state(chunk[1, 2])))
    np.testing.assert_allclose(paths[1, 3], want, atol=1e-12)
    want0, _ = robot.fk_numpy(np.asarray(robot.qpos_from_state(start[0])))
    np.testing.assert_allclose(paths[0, 0], want0, atol=1e-12)


def test_noise_correlation():
    rng = np.random.default_rng(1)
    noise = rng.standard_normal((3, 50, 32))
    data = rng.standard_normal((3, 50, 32))
    valid = np.ones((3, 50), bool)
    joints = np.r_[0:7, 8:15]
    assert imitation.noise_correlation(noise * 0.5 + 1.0, noise, joints, valid) == pytest.approx(1.0)
    assert abs(imitation.noise_correlation(data, noise, joints, valid)) < 0.05
    mixed = 0.25 * noise + data
    want = np.corrcoef(mixed[..., joints].ravel(), noise[..., joints].ravel())[0, 1]
    assert imitation.noise_correlation(mixed, noise, joints, valid) == pytest.approx(want)
    valid[:, 40:] = False
    mixed[:, 40:] = noise[:, 40:]  # padded steps are left out
    want = np.corrcoef(mixed[:, :40][..., joints].ravel(), noise[:, :40][..., joints].ravel())[0, 1]
    assert imitation.noise_correlation(mixed, noise, joints, valid) == pytest.approx(want)
    with unchecked(), pytest.raises(ValueError, match="differ in shape"):
        imitation.noise_correlation(mixed[:1], noise, joints, valid)


def test_config_errors():
    with pytest.raises(ValueError, match="frames_per_episode"):
        imitation.ImitationConfig(frames_per_episode=0)
    with pytest.raises(ValueError, match="max_episodes"):
        imitation.ImitationConfig(max_episodes=0)


# ------------------------------------------------------------------------------------------- the slow check
ZM_STEPS = 1000  # z_M updates of batch 8 on the two episodes (the tiny config's lr; it runs 800 in the quickstart)
MAX_TCP_RMS_MM = 10.0
MAX_NOISE_CORR = 0.1


@pytest.mark.long
def test_policy_imitates_its_training_episodes(tmp_path, monkeypatch):
    from amc_jax.config import load_config
    from amc_jax.data import NormStats
    from amc_jax.data import compute_norm_stats
    from amc_jax.data.loader import _default_tokenizer
    from amc_jax.data.loader import make_source
    from amc_jax.data.norm import STATS_FILENAME
    from amc_jax.eval.policy import InferencePolicy
    from amc_jax.kinematics import Robot
    from amc_jax.lerobot import LeRobotDataset
    from amc_jax.nn.routes import build_model
    from amc_jax.sim.generate import generate
    from amc_jax.sim.generate import make_jobs
    from amc_jax.train import train

    data = tmp_path / "data"
    jobs = make_jobs(["atomic"], {"atomic": 2}, {}, seed=0, image_size=(32, 32), render=True)
    generate(data, jobs, workers=1, image_mode="png", progress_bar=False)
    compute_norm_stats(LeRobotDataset(str(data)), splits=("train",), progress=False).save(data / STATS_FILENAME)

    over = ["progress=false", "tensorboard=false", "async_save=false", "cf_from_frac=null",
            "stabilize_from_frac=null", f"save_interval={ZM_STEPS}", "log_interval=50"]  # fmt: skip
    cfg = load_config(f"zm.py:tiny,dataset={data},steps={ZM_STEPS}", over)
    # One device: the suite's 8 fake CPU devices on 2 cores make every step a cross-device rendezvous, and with the
    # 128-wide expert a straggling device beside another test worker aborted the process (XLA's CPU collectives).
    import jax

    from amc_jax.training import sharding

    one = sharding.make_mesh
    monkeypatch.setattr(
        sharding, "make_mesh", lambda fsdp=1, data=None, devices=None: one(fsdp, data, jax.devices()[:1])
    )
    res = train(cfg, tmp_path / "zm")
    model, _, _ = build_model(cfg)
    policy = InferencePolicy(model, res.state.params, NormStats.load(cfg.data.norm_stats_path),
                             _default_tokenizer(cfg.data)(), compiler_options=FAST)  # fmt: skip
    source = make_source(cfg.data, split="train")
    out = imitation.run_on_source(policy, source, Robot.builtin(), imitation.ImitationConfig(frames_per_episode=4))
    imitation.write_outputs(out, tmp_path / "eval")
    s = out["summary"]
    print(imitation.format_summary(s))
    assert s["frames"] == 8 and s["moving_arms"] >= 4
    assert s["tcp_rms_mm"] < MAX_TCP_RMS_MM, imitation.format_summary(s)
    assert s["noise_corr"] < MAX_NOISE_CORR, imitation.format_summary(s)
    # the chunks are about as smooth as the demonstrations
    assert s["tcp_step_pred_mm"] < 2.0 * s["tcp_step_demo_mm"], imitation.format_summary(s)
