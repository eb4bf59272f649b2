"""theta_max from the train config: `--set model.theta_max_deg` reaches the op, the hinge and the export, and the
retired loss knob `loss.cap_angle_deg` cannot separate them again (old configs that carry it still load)."""

from __future__ import annotations

import json
import math
import warnings

import pytest

from amc_jax.config import ConfigError
from amc_jax.config import config_from_dict
from amc_jax.config import config_to_dict
from amc_jax.config import load_config
from amc_jax.export import config_dict
from amc_jax.nn import amc as amc_mod
from amc_jax.nn import force as force_mod
from amc_jax.nn.config import ModelOptions
from amc_jax.nn.policy import policy_param_shapes
from amc_jax.nn.routes import build_model
from amc_jax.train import build_policy
from amc_jax.training.train_config import TrainConfig

SET = ["model.theta_max_deg=30", "model.force_theta_max_deg=25"]


@pytest.fixture(scope="module")
def cfg():
    return load_config("zm.py:tiny", SET)


def test_the_bound_is_recorded_in_the_config(cfg):
    assert cfg.model == ModelOptions(theta_max_deg=30.0, force_theta_max_deg=25.0)
    saved = json.loads(json.dumps(config_to_dict(cfg)))  # the checkpoint's config asset
    assert saved["model"] == {
        "theta_max_deg": 30.0, "force_theta_max_deg": 25.0, "force_channels": None, "remat_policy": None,
        "depth": None, "num_heads": None, "num_kv_heads": None, "head_dim": None, "state_token": False,
    }  # fmt: skip
    assert config_from_dict(TrainConfig, saved).model == cfg.model
    old = {k: v for k, v in saved.items() if k != "model"}  # a config written before the section existed
    assert config_from_dict(TrainConfig, old).model == ModelOptions()
    with pytest.raises(ConfigError, match=r"\(0, 180\]"):
        load_config("zm.py:tiny", ["model.theta_max_deg=0"])


def test_the_bound_reaches_the_op_the_hinge_and_the_export(cfg, monkeypatch):
    seen = {"amc": [], "force": []}

    def recorder(name, op):
        def wrapped(b, r, theta_max):
            seen[name].append(theta_max)
            return op(b, r, theta_max)

        return wrapped

    monkeypatch.setattr(amc_mod, "spherical_update", recorder("amc", amc_mod.spherical_update))
    monkeypatch.setattr(force_mod, "spherical_update", recorder("force", force_mod.spherical_update))
    model, _, _ = build_model(cfg)
    policy_param_shapes(model)  # traces z_M = S(d, r; .) and z_exec = S(z_M, z_F; .) (nothing allocated)
    for name, deg in (("amc", 30), ("force", 25)):
        assert seen[name] and all(t == pytest.approx(math.radians(deg)) for t in seen[name]), (name, seen[name])
    # the objectives' hinges read the model's values
    policy = build_policy(cfg, model)
    assert policy.theta_max == pytest.approx(math.radians(30))
    assert policy.force_theta_max == pytest.approx(math.radians(25))
    # the export's config.json carries them (amc_torch reads amc.theta_max / force.theta_max)
    exported = json.loads(json.dumps(config_dict(model.config, model.amc_config, model.force_config)))
    assert exported["amc"]["theta_max"] == pytest.approx(math.radians(30))
    assert exported["force"]["theta_max"] == pytest.approx(math.radians(25))
    assert "free_angle" not in exported["amc"] and "tau" not in exported["amc"]
    assert "free_angle" not in exported["force"]


def test_plain_routes_have_no_bound():
    cfg = load_config("baseline_pi05.py:variant=tiny")
    model, _, _ = build_model(cfg)
    with pytest.raises(AttributeError, match="no theta_max"):
        _ = build_policy(cfg, model).theta_max


def test_the_retired_hinge_knob_is_refused_and_old_configs_load(cfg):
    with pytest.raises(ConfigError, match="model.theta_max_deg"):
        load_config("zm.py:tiny", ["loss.cap_angle_deg=30"])
    saved = json.loads(json.dumps(config_to_dict(cfg)))
    old = json.loads(json.dumps(saved))
    old["loss"].update(cap_angle_deg=45.0, arm_channels=[[8, 15], [0, 7]], samples_per_frame=4, time_beta=[1.5, 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the values the code now uses load silently
        assert config_from_dict(TrainConfig, old) == cfg
    old["loss"]["cap_angle_deg"] = 30.0  # a run whose hinge had been separated from the bound
    with pytest.warns(UserWarning, match=r"loss.cap_angle_deg' = 30.0 is no longer a setting.*model.theta_max_deg"):
        assert config_from_dict(TrainConfig, old) == cfg
    with pytest.raises(ConfigError, match="unknown config key 'loss.cap_angle'"):
        config_from_dict(TrainConfig, {**saved, "loss": {**saved["loss"], "cap_angle": 1.0}})


def test_removed_dead_fields():
    with pytest.raises(TypeError):
        amc_mod.AMCConfig(free_angle=0.3)
    with pytest.raises(TypeError):
        amc_mod.AMCConfig(tau=0.1)
    with pytest.raises(TypeError):
        force_mod.ForceConfig(free_angle=0.3)


def test_the_remat_policy_is_a_model_option():
    cfg = load_config("zm.py:tiny", ["model.remat_policy=save_attention"])
    model, _, _ = build_model(cfg)
    assert model.config.remat_policy == "save_attention"
    with pytest.raises(ConfigError, match="remat_policy"):
        load_config("zm.py:tiny", ["model.remat_policy=everything"])


def test_architecture_options_reach_every_route():
    """--set model.head_dim / depth / state_token rebuild the joint attention of both experts on every route, and the
    state token adds one prefix token and its state_proj parameters (in the vlm group)."""
    from amc_jax.nn.routes import ROUTES
    from amc_jax.nn.routes import get_route
    from amc_jax.training.stages import group_of

    opts = ModelOptions(head_dim=32, depth=3, state_token=True)
    for name in ROUTES:
        c = get_route(name).build("tiny", options=opts).config
        assert (c.llm.head_dim, c.expert.head_dim, c.llm.depth, c.expert.depth) == (32, 32, 3, 3), name
        assert c.state_token and c.prefix_len == get_route(name).build("tiny").config.prefix_len + 1
    assert group_of("state_proj/kernel") == "vlm"
    with pytest.raises(ValueError, match="head_dim"):
        ModelOptions(head_dim=0)
