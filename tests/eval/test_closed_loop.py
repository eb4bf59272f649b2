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
