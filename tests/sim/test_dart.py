"""DART execution noise (`sim.perturb`, `record_episode(noise=...)`, `generate --dart-sigma`): the OU process against
its closed-form moments, the recorded frames (clean commands, perturbed states), and the copies a dataset gets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from amc_jax.eval.closed_loop import replay_layouts
from amc_jax.lerobot import LeRobotDataset
from amc_jax.sim.env import SimEnv
from amc_jax.sim.generate import generate
from amc_jax.sim.generate import main
from amc_jax.sim.generate import make_jobs
from amc_jax.sim.perturb import ARM_JOINT_DIMS
from amc_jax.sim.perturb import ExecutionNoise
from amc_jax.sim.recorder import record_episode


def test_ou_moments_match_the_closed_form():
    # x_n from x_0 = 0: Var = sigma^2 (1 - a^(2n)), Cov(x_n, x_{n+k}) = a^k Var(x_n), a = exp(-1 / tau) (float64)
    sigma, tau, n, k, draws = 0.02, 6.0, 4, 6, 4000
    xs = []
    for seed in range(draws):
        proc = ExecutionNoise(sigma, tau).process(seed)
        xs.append(np.stack([proc.next() for _ in range(n + k)]))
    xs = np.asarray(xs)  # (draws, n + k, 16)
    a = np.exp(-1.0 / tau)
    var_n = sigma**2 * (1 - a ** (2 * n))
    arm = xs[..., ARM_JOINT_DIMS]
    np.testing.assert_allclose(arm[:, n - 1].var(axis=0).mean(), var_n, rtol=0.05)
    cov = np.mean(arm[:, n - 1] * arm[:, n - 1 + k])
    np.testing.assert_allclose(cov, a**k * var_n, rtol=0.1)
    assert np.all(xs[..., [7, 15]] == 0.0)  # grippers are never perturbed
    # stationary std after many correlation times
    proc = ExecutionNoise(sigma, tau).process(0)
    long = np.stack([proc.next() for _ in range(20000)])[200:, ARM_JOINT_DIMS]
    np.testing.assert_allclose(long.std(), sigma, rtol=0.05)


@pytest.mark.parametrize(("sigma", "tau", "match"), [(-0.01, 15.0, "sigma"), (float("nan"), 15.0, "sigma"),
                                                    (0.01, 0.0, "tau_steps")])  # fmt: skip
def test_bad_noise_is_named(sigma, tau, match):
    with pytest.raises(ValueError, match=match):
        ExecutionNoise(sigma, tau)


def test_noisy_episode_records_clean_commands_from_perturbed_states():
    clean, _ = record_episode("atomic", 5, "train", render=False)
    noise = ExecutionNoise(0.02)
    noisy, summary = record_episode("atomic", 5, "train", render=False, noise=noise, noise_seed=3)
    # the atomic expert scripts its commands from its own commanded path: the same commands, other states
    np.testing.assert_array_equal(noisy.frames["action"], clean.frames["action"])
    dev = np.abs(noisy.frames["observation.state"] - clean.frames["observation.state"])[:, ARM_JOINT_DIMS]
    assert dev.max() > 0.01
    assert summary["execution_noise"] == {**noise.to_json(), "seed": 3} and noisy.meta["execution_noise"]["seed"] == 3
    assert 0.005 < summary["noise_rms_rad"] < 0.04
    # the recorded states are what executing command + the same offsets gives
    proc = noise.process(3)
    with SimEnv.make("atomic", 5, "train", render=False) as env:
        for t in range(noisy.length - 1):
            obs = env.step_action(noisy.frames["action"][t, :16].astype(np.float64) + proc.next(), render=False)
            np.testing.assert_allclose(noisy.frames["observation.state"][t + 1], obs["state"], atol=1e-6)


def test_dart_copies_share_their_layout_and_stay_out_of_evaluation_splits(tmp_path):
    noise = ExecutionNoise(0.01)
    jobs = make_jobs(["atomic"], {"atomic": 2}, {"atomic": 1}, seed=0, image_size=(16, 16), render=False,
                     heldout_episodes={"atomic": 1}, noise=noise, noise_copies=2)  # fmt: skip
    assert [(j.split, j.copies) for j in jobs] == [("train", 2), ("train", 2), ("ood", 0), ("heldout", 0)]
    report = generate(tmp_path / "d", jobs, workers=1, progress_bar=False)
    ds = LeRobotDataset(tmp_path / "d")
    metas = [ds.episode_meta(e) for e in range(ds.num_episodes)]
    seeds = [m["seed"] for m in metas]
    assert len(report["episodes"]) == ds.num_episodes == 2 * 3 + 2
    assert seeds[0] == seeds[1] == seeds[2] != seeds[3] == seeds[4] == seeds[5]
    noisy = [m.get("execution_noise") is not None for m in metas]
    assert noisy == [False, True, True, False, True, True, False, False]
    noise_meta = [json.loads(m["execution_noise"]) for m in metas[1:3]]  # episode extras are stored as JSON text
    assert noise_meta[0]["sigma_rad"] == 0.01 and noise_meta[0]["seed"] != noise_meta[1]["seed"]
    assert [m["split"] for m in metas] == ["train"] * 6 + ["ood", "heldout"]
    info = json.loads((tmp_path / "d" / "meta" / "info.json").read_text())
    assert info["amc"]["execution_noise"] == {**noise.to_json(), "copies_per_train_layout": 2}
    # the replay mode runs each recorded layout once, cycling when asked for more trials than layouts
    assert replay_layouts(ds, "atomic", "train", 3) == [(0, seeds[0]), (3, seeds[3]), (0, seeds[0])]


def test_cli_rejects_bad_dart_arguments(tmp_path):
    with pytest.raises(SystemExit):
        main(["--task", "atomic", "--episodes", "1", "--out", str(tmp_path / "x"), "--dart-sigma", "0.01",
              "--dart-copies", "0"])  # fmt: skip
    with pytest.raises(SystemExit):
        main(["--task", "atomic", "--episodes", "1", "--out", str(tmp_path / "y"), "--dart-sigma", "0.01",
              "--dart-tau", "-1"])  # fmt: skip
