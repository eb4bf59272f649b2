"""Closed loop on the tiny model in the simulator: one short Plug trial with a recording subtask source (called at
every horizon start with (env, obs, t)), RTC bookkeeping (50-step horizons, frames in the wrench history), outputs."""

import numpy as np
import pytest

from amc_jax.eval import closed_loop as cl
from amc_jax.eval.policy import InferenceConfig
from amc_jax.eval.policy import InferencePolicy
from tests.eval.conftest import FAST


def test_config_validation():
    with pytest.raises(ValueError, match="unknown closed-loop tasks"):
        cl.ClosedLoopConfig(tasks=("plug", "drawer"))
    with pytest.raises(ValueError, match="trials"):
        cl.ClosedLoopConfig(trials=0)


@pytest.mark.slow
def test_short_plug_trial(tiny, tmp_path):
    model, params, stats, tok = tiny
    pol = InferencePolicy(model, params, stats, tok, InferenceConfig(num_steps=2), compiler_options=FAST)
    calls = []

    def source(env, obs, t):
        calls.append((t, obs["state"].shape, sorted(obs["images"])))
        return "open the drawer"

    cfg = cl.ClosedLoopConfig(tasks=("plug",), trials=1, max_steps=60, image_size=(32, 32))
    res = cl.run_closed_loop(pol, tmp_path, cfg, subtask_source=source)
    trial = res["trials"]["plug"][0]
    assert trial["steps"] == 60 and 0.0 <= trial["progress"] <= 1.0
    assert [c[0] for c in calls] == [0, 50]  # one VLM pass per 50-step horizon
    assert calls[0][1] == (16,) and calls[0][2] == ["base", "left_wrist", "right_wrist"]
    assert res["table"]["plug"] == pytest.approx(100 * trial["progress"])
    for f in ("closed_loop.md", "closed_loop.json", "closed_loop.png"):
        assert (tmp_path / f).exists()
    assert np.isfinite(res["table"]["plug"])


def test_oracles_name_vocabulary_subtasks():
    from amc_jax.sim import vocab
    from amc_jax.sim.env import SimEnv

    src = cl.task_state_oracle()
    with SimEnv.make("plug", 3, "train", render=False) as env:
        obs = env.observe()
        first = src(env, obs, 0)
        assert first in vocab.PLUG_SUBTASKS
        assert src(env, obs, 1) == first  # 1 Hz: unchanged between ticks
    exp = cl.expert_oracle("plug", 3, "train")
    assert exp(None, None, 0) == vocab.PLUG_SUBTASKS[0] and exp(None, None, 10**6) == exp.schedule[-1]
    assert set(exp.schedule) <= set(vocab.PLUG_SUBTASKS)


def _set_joint(env, name, value):
    import mujoco

    j = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_JOINT, name)
    env.data.qpos[env.model.jnt_qposadr[j]] = value
    env.data.qvel[env.model.jnt_dofadr[j]] = 0.0
    mujoco.mj_forward(env.model, env.data)


def test_milestone_tracker_keeps_a_lost_stage():
    """Scripted physics states: the drawer opened then closed again earns the point by milestones, not finally;
    the vase turned half a turn and back keeps its half-turn point; the component sums are the family's points."""
    from amc_jax.sim import scoring
    from amc_jax.sim.env import SimEnv

    with SimEnv.make("plug", 3, "train", render=False) as env:
        tr = scoring.MilestoneTracker("plug")
        tr.update(env.model, env.data, env.layout)
        assert tr.points == tr.final == 0.0
        _set_joint(env, scoring.PLUG_DRAWER_JOINT, env.layout.params["drawer_open_threshold"] + 0.02)
        tr.update(env.model, env.data, env.layout)
        assert tr.points == tr.final == scoring.plug_points(env.model, env.data, env.layout) == 1.0
        _set_joint(env, scoring.PLUG_DRAWER_JOINT, 0.0)
        tr.update(env.model, env.data, env.layout)
        assert (tr.points, tr.final) == (1.0, 0.0)
    with SimEnv.make("vase", 3, "train", render=False) as env:
        tr = scoring.MilestoneTracker("vase")
        for theta in (0.0, np.pi, 0.2):
            _set_joint(env, scoring.VASE_HINGE, theta)
            tr.update(env.model, env.data, env.layout)
            assert tr.final == scoring.vase_points(env.model, env.data, env.layout)
        assert tr.components[0] == 1.0 and tr.points == 1.0 and tr.final == 0.0
    with pytest.raises(ValueError, match="no milestone scoring"):
        scoring.MilestoneTracker("atomic")
    with pytest.raises(RuntimeError, match="never called"):
        _ = scoring.MilestoneTracker("plug").points


class _HoldRunner:
    """A stand-in RTC runner that holds the current joints (no model): the trial's physics is then scripted."""

    offsets = (0, 10, 20, 30, 40)

    def __init__(self, env):
        self.env = env
        self.policy = type("P", (), {"horizon": 50, "noise": staticmethod(lambda rng, b: None)})()

    def new_history(self):  # the EpisodeRunner protocol (a list takes the observations as a WrenchHistory would)
        return []

    def start(self, obs, prompt, hist, noise=None):
        return np.repeat(self.env.state16()[None], 50, 0)

    def update(self, offset, hist):
        return np.repeat(self.env.state16()[None], 50, 0)


def test_run_episode_scores_milestones_reached_then_lost(monkeypatch):
    """A scripted trajectory (drawer forced open from step 10 to 30, closed after): the trial earns 1 of 4 Plug points
    by milestones (progress 0.25, the primary Plug score) and 0 by its final state."""
    import jax

    from amc_jax.sim import scoring
    from amc_jax.sim.env import SimEnv

    with SimEnv.make("plug", 3, "train", render=False) as env:
        orig = env.step_action
        opened = env.layout.params["drawer_open_threshold"] + 0.02

        def scripted(a, render=None):
            obs = orig(a, render=render)
            if 10 <= env.steps <= 30:
                _set_joint(env, scoring.PLUG_DRAWER_JOINT, opened)
            elif env.steps > 30:
                _set_joint(env, scoring.PLUG_DRAWER_JOINT, 0.0)
            return obs

        monkeypatch.setattr(env, "step_action", scripted)
        r = cl.run_episode(_HoldRunner(env), env, lambda e, o, t: "open the drawer", jax.random.key(0), 60,
                           primary=cl.PRIMARY["plug"])  # fmt: skip
    assert r["steps"] == 60 and not r["success"]
    assert (r["points_milestone"], r["points_final"], r["max_points"]) == (1.0, 0.0, 4.0)
    assert r["progress_milestone"] == 0.25 and r["progress_final"] == 0.0 and r["progress"] == 0.25
    rows = cl.summarize([{"task": "plug", "primary": "milestone", **r}, {"task": "plug", "primary": "milestone",
                         **dict(r, progress_milestone=0.75, success=True)}])  # fmt: skip
    assert rows[0]["progress"] == 50.0 and rows[0]["progress_final"] == 0.0 and rows[0]["success"] == 50.0
    from scipy import stats as sps

    ref = sps.ttest_1samp([0.25, 0.75], 0.0).confidence_interval(0.95)
    assert rows[0]["progress_ci"] == [pytest.approx(0.0), pytest.approx(100 * min(ref.high, 1.0))]
    assert rows[0]["success_ci"] == [pytest.approx(100 * v) for v in sps.binomtest(1, 2).proportion_ci(
        method="wilson")]  # fmt: skip
