"""The route registry: names (the old name none maps to plain, unknown names list the known ones), each route
builds its own network, `build_model` checks the data's input sizes, and the capability flags say what each route
supports. (Stage masks from the registry: tests/training/test_baselines.py; sampling: tests/nn/test_sampling_pins.py.)
"""

from __future__ import annotations

import types

import pytest

from amc_jax.nn import routes
from amc_jax.nn.forcevla import ForceVLA
from amc_jax.nn.policy import AMCPolicy
from amc_jax.nn.policy import PlainPolicy


def test_names_and_aliases():
    assert tuple(routes.ROUTES) == ("amc", "plain", "forcevla")
    assert routes.canonical_route("none") == "plain"  # configs and checkpoints written before the rename
    assert routes.get_route("none") is routes.get_route("plain") is routes.ROUTES["plain"]
    assert routes.get_route(routes.ROUTES["amc"]).name == "amc"
    with pytest.raises(ValueError, match=r"unknown route 'pi0'; known: \('amc', 'plain', 'forcevla'\)"):
        routes.get_route("pi0")


def test_capabilities():
    amc, plain, fv = (routes.get_route(n) for n in ("amc", "plain", "forcevla"))
    assert amc.amc_objectives and amc.latent and amc.uses_force and not amc.guidance and not amc.force_token
    assert not plain.amc_objectives and not plain.latent and not plain.uses_force and plain.guidance
    assert fv.force_token and fv.uses_force and not fv.latent and not fv.guidance and fv.encode_kwargs is not None
    assert set(plain.groups) < set(fv.groups) < set(amc.groups)
    assert fv.extra_trainable == ("force_adapter",) and not amc.extra_trainable and not plain.extra_trainable
    with pytest.raises(ValueError, match=r"route 'forcevla' trains stages \('zm',\) only, got stage 'zt'"):
        fv.check_stage("zt")


def test_guidance_rule_is_the_routes_everywhere():
    """One rule, one message: a route without a guided sampler refuses RSS guidance in the training config, the
    inference config and the checkpoint loader alike (`Route.check_guidance`); the plain route's sampler is
    `routes.guided_sample`."""
    import dataclasses

    from amc_jax.config import load_config
    from amc_jax.eval.policy import InferenceConfig

    plain = routes.get_route("plain")
    assert plain.guided_sample is routes.guided_sample and plain.guidance
    plain.check_guidance(1.25)
    plain.check_guidance(None)
    routes.get_route("amc").check_guidance(None)  # no guidance asked: every route is fine
    want = r"guidance \(RSS guided sampling\) needs route 'plain', got route 'forcevla'"
    with pytest.raises(ValueError, match=want):
        routes.get_route("forcevla").check_guidance(1.25)
    with pytest.raises(ValueError, match="InferenceConfig." + want):
        InferenceConfig(route="forcevla", guidance=1.25)
    cfg = load_config("configs/baseline_forcevla.py:tiny")
    with pytest.raises(ValueError, match=want):
        dataclasses.replace(cfg, guidance=1.25)


class _Kernels:
    """Records what a route's `condition` asks of the backend (`routes.RouteKernels`)."""

    def __init__(self):
        self.calls = []

    def force_correct(self, z_m, force, offset):
        self.calls.append(("force_correct", offset))
        return ("z_exec", z_m, offset)

    def refuse(self, prefix, force):
        self.calls.append(("refuse",))
        return ("refused", prefix)


def test_each_route_conditions_an_rtc_step_itself():
    """What the wrench does at an RTC step is the route's, over the backend's kernels: AMC corrects z from the
    horizon's z_M at every offset (z_M itself without force input); ForceVLA refreshes the prefix fusion at updates
    only (its encode read the wrench at offset 0) and has no latent; the plain backbone ignores the wrench."""
    force = ("slow", "fast", "valid")
    amc, plain, fv = (routes.get_route(n) for n in ("amc", "plain", "forcevla"))
    k = _Kernels()
    assert amc.condition(k, "pre", "z_m", force, 0) == ("pre", ("z_exec", "z_m", 0))
    assert amc.condition(k, "pre", "z_m", force, 20) == ("pre", ("z_exec", "z_m", 20))
    assert amc.condition(k, "pre", "z_m", None, 20) == ("pre", "z_m")
    assert k.calls == [("force_correct", 0), ("force_correct", 20)]
    k = _Kernels()
    assert fv.condition(k, "pre", None, force, 0) == ("pre", None)
    assert fv.condition(k, "pre", None, force, 10) == (("refused", "pre"), None)
    assert fv.condition(k, "pre", None, None, 10) == ("pre", None)
    assert k.calls == [("refuse",)]
    k = _Kernels()
    assert plain.condition(k, "pre", None, force, 10) == ("pre", None) and not k.calls


@pytest.mark.parametrize(("name", "cls"), [("amc", AMCPolicy), ("plain", PlainPolicy), ("forcevla", ForceVLA)])
def test_each_route_builds_its_network(name, cls):
    r = routes.get_route(name)
    model = r.build("tiny")
    assert type(model) is cls and r.model_class is cls
    r.check_model(model)
    other = routes.get_route("plain" if name != "plain" else "amc").build("tiny")
    with pytest.raises(TypeError, match=f"route '{name}' needs a {cls.__name__} model"):
        r.check_model(other)
    if name == "forcevla":
        assert model.force_dim == routes.FORCEVLA_FORCE_DIM == 12
    if name == "plain":
        assert not model.config.amc_xattn


def _cfg(route, image_size=(32, 32), vision=True, max_token_len=96):
    data = types.SimpleNamespace(image_size=image_size, vision=vision, max_token_len=max_token_len)
    return types.SimpleNamespace(route=route, model_variant="tiny", data=data)


def test_build_model_checks_the_data():
    model, init, shapes = routes.build_model(_cfg("none", image_size=(64, 64), vision=False))  # no images read
    assert isinstance(model, PlainPolicy) and callable(init)
    assert "PaliGemma" in shapes and "amc" not in shapes
    with pytest.raises(ValueError, match="image_size"):
        routes.build_model(_cfg("amc", image_size=(64, 64)))
    with pytest.raises(ValueError, match="max_token_len"):
        routes.build_model(_cfg("forcevla", max_token_len=10))
    with pytest.raises(ValueError, match="unknown route"):
        routes.build_model(_cfg("pi0"))


def test_forcevla_encode_kwargs_needs_the_wrench():
    with pytest.raises(KeyError, match="wrench_slow"):
        routes.get_route("forcevla").encode_kwargs({"actions": None})
