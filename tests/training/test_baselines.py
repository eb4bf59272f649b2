"""Baseline routes in the trainer: `TrainConfig.route` builds the right model (plain pi0.5 / ForceVLA / AMC, through
the registry `amc_jax.nn.routes`), the
route's stage mask trains what it says (and refuses empty or foreign sets), the plain flow loss equals an
independent uncached computation, vision-free "mask" encodes keep the image slots masked, and each baseline config
trains 2 steps on the tiny variant with fake data through `amc_jax.train.train`.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amc_jax import train as train_lib
from amc_jax.config import load_config
from amc_jax.data import make_dataset
from amc_jax.data.loader import fake_null_prompt
from amc_jax.nn import routes
from amc_jax.nn.pi05 import Observation
from amc_jax.ops.flow import sample_time
from amc_jax.paths import flatten
from amc_jax.training import losses
from amc_jax.training import stages
from amc_jax.training.model_view import LinenPolicy
from amc_jax.typing import unchecked

CONFIGS = pathlib.Path(__file__).resolve().parents[2] / "configs"
FAST = {"xla_backend_optimization_level": 0}
# every baseline trains 2 steps, batch 8 (the 8 fake CPU devices), no warmup, everything synchronous and quiet
SMOKE = ["warmup_steps=0", "num_steps=2", "batch_size=8", "log_interval=1", "save_interval=2", "progress=false",
         "tensorboard=false", "async_save=false"]  # fmt: skip


def _cfg(spec, *over):
    return load_config(str(CONFIGS / spec), list(over))


def _zm(route, **kw):
    cfg = _cfg("zm.py:tiny")
    return dataclasses.replace(cfg, cf_from_frac=None, stabilize_from_frac=None, route=route, **kw)


def _top(shapes) -> set[str]:
    return set(flatten(shapes))


# ------------------------------------------------------------------------------------------- models and masks
def test_route_plain_is_the_plain_backbone():
    from amc_jax.nn import Pi05
    from amc_jax.nn import get_variant
    from amc_jax.nn import param_shapes

    model, _, shapes = routes.build_model(_zm("plain"))
    paths = _top(shapes)
    assert not any(p.startswith(("amc/", "force/")) or "/amc_xattn/" in p for p in paths)
    # exactly the parameter tree of pi0.5 (openpi names), so openpi / init_from checkpoints load unchanged
    assert paths == _top(param_shapes(Pi05(get_variant("tiny"))))
    groups = stages.count_by_group(shapes)
    assert {g for g, n in groups.items() if n} == {"vlm", "action_expert"}
    mask = flatten(stages.route_mask(shapes, "zm", "plain"))
    assert all(mask.values())  # zm trains vlm + action_expert: everything the plain backbone has
    assert type(model).__name__ == "PlainPolicy"


def test_route_forcevla_trains_its_fusion():
    model, _, shapes = routes.build_model(_zm("forcevla"))
    groups = stages.count_by_group(shapes)
    assert {g for g, n in groups.items() if n} == {"vlm", "action_expert", "force_adapter"}
    assert not any(p.startswith("amc/") or "/amc_xattn/" in p for p in _top(shapes))
    mask = flatten(stages.route_mask(shapes, "zm", "forcevla"))
    fusion = [p for p in mask if p.startswith("force/adapter/")]
    assert fusion and all(mask[p] for p in fusion)
    assert type(model).__name__ == "ForceVLA"


def test_route_amc_mask_unchanged():
    _, _, shapes = routes.build_model(_cfg("zm.py:tiny"))
    for st in stages.STAGES:
        want = flatten(stages.trainable_mask(shapes, st))
        assert flatten(stages.route_mask(shapes, st, "amc")) == want


def test_route_mask_refuses_empty_foreign_and_missing():
    _, _, plain = routes.build_model(_zm("plain"))
    _, _, amc = routes.build_model(_cfg("zm.py:tiny"))
    with pytest.raises(ValueError, match="trains stages"):
        stages.route_mask(plain, "b1", "plain")
    with pytest.raises(ValueError, match="does not own"):
        stages.route_mask(amc, "zm", "plain")  # an AMC tree trained as if it were the plain backbone
    with pytest.raises(ValueError, match="match no parameter"):
        stages.route_mask(plain, "zm", "forcevla")  # force_adapter is trainable but absent
    empty = stages.StageConfig("zt", ("atomic",), 10, 1e-4, 1e-5, 1)  # a z_T variant training only AMC groups
    with pytest.raises(ValueError, match="no trainable group"):
        stages.route_mask(plain, empty, "plain")
    with pytest.raises(ValueError, match="unknown route"):
        stages.route_trainable("zm", "pi0")
    assert stages.route_trainable("zt", "plain") == ("vlm", "action_expert")
    assert stages.route_trainable("zt", "none") == ("vlm", "action_expert")  # the old name of plain
    assert stages.route_trainable("zm", "forcevla") == ("vlm", "action_expert", "force_adapter")


def test_train_config_route_validation():
    with pytest.raises(ValueError, match="unknown route"):
        _zm("pi0")
    with pytest.raises(ValueError, match="trains stages"):
        dataclasses.replace(_cfg("b2.py:tiny"), route="plain")
    with pytest.raises(ValueError, match="cf_from_frac must be None"):
        dataclasses.replace(_cfg("zm.py:tiny"), route="plain")
    with pytest.raises(ValueError, match="vision_free_images"):
        dataclasses.replace(_cfg("zm.py:tiny"), vision_free_images="blur")
    with pytest.raises(ValueError, match="prompt_dropout"):
        _zm("plain", guidance=1.25)  # guidance without null-prompt training
    cfg = _zm("plain")
    with pytest.raises(ValueError, match="route 'plain'"):
        _zm("forcevla", guidance=1.25, data=cfg.data.replace(prompt_dropout=0.1))
    assert _zm("plain", guidance=1.25, data=cfg.data.replace(prompt_dropout=0.1)).guidance == 1.25


def test_registry_groups_are_the_stage_groups():
    """The registry names groups by string (nn sits below training): they must be `stages.GROUPS` names, and the
    AMC route owns every group."""
    for r in routes.ROUTES.values():
        assert set(r.groups) <= set(stages.GROUPS) and set(r.extra_trainable) <= set(r.groups), r.name
        assert set(r.stages) <= set(stages.STAGES), r.name
    assert set(routes.get_route("amc").groups) == set(stages.GROUPS)


def test_configs_written_with_route_none_still_load(tmp_path):
    """Configs and checkpoints written before the rename say route none: they load as route plain."""
    import json

    from amc_jax.config import apply_overrides
    from amc_jax.config import config_from_dict
    from amc_jax.config import load_saved_config
    from amc_jax.config import save_config
    from amc_jax.training.train_config import TrainConfig

    cfg = _cfg("baseline_pi05.py:tiny")
    path = save_config(cfg, tmp_path)
    old = json.loads(path.read_text())
    assert old["route"] == "plain"
    old["route"] = "none"
    path.write_text(json.dumps(old))
    loaded = load_saved_config(TrainConfig, tmp_path)
    assert loaded.route == "plain" and loaded == cfg
    assert config_from_dict(TrainConfig, old) == cfg  # the checkpoint config asset path (amc_jax.eval.cli)
    assert (
        apply_overrides(_cfg("zm.py:tiny", "cf_from_frac=null", "stabilize_from_frac=null"), ["route=none"]).route
        == "plain"
    )
    assert dataclasses.replace(cfg, route="none").route == "plain"
    with pytest.raises(ValueError, match="known: \\('amc', 'plain', 'forcevla'\\)"):
        dataclasses.replace(cfg, route="pi0")


# ------------------------------------------------------------------------------------------- the plain flow loss
def _fake_batch(cfg, n=2, seed=0):
    it = iter(make_dataset(cfg.data, global_batch=n, seed=seed))
    b = next(it)
    b["tokenized_prompt"] = (b["tokenized_prompt"] % 257).astype(np.int32)  # the tiny model's vocabulary
    return jax.tree.map(jnp.asarray, b)


@pytest.fixture(scope="module")
def plain():
    cfg = _zm("plain")
    model, init, _ = routes.build_model(cfg)
    params = jax.jit(init, compiler_options=FAST)(jax.random.key(0))
    return cfg, model, params


def test_flow_loss_matches_uncached_reference(plain):
    """losses.flow_loss (cached prefix + expert) equals the float64 masked mean over the uncached joint pass."""
    cfg, model, params = plain
    batch = _fake_batch(cfg)
    fm = np.asarray(batch["flow_mask"], np.float64)
    fm[:, -5:] = 0.0  # a non-trivial mask: the mean must be over the masked elements only
    batch["flow_mask"] = jnp.asarray(fm, jnp.float32)
    policy = train_lib.build_policy(cfg, model)
    rng = jax.random.key(3)
    loss, metrics = jax.jit(lambda p, b, r: losses.flow_loss(policy, p, b, r, cfg.loss), compiler_options=FAST)(
        params, batch, rng
    )

    # the same noise and time draws, then the uncached forward pass and the loss in float64
    k_noise, k_time = jax.random.split(rng)
    a = np.asarray(batch["actions"], np.float64)
    noise = np.asarray(jax.random.normal(k_noise, a.shape, jnp.float32), np.float64)
    t = np.asarray(sample_time(k_time, (a.shape[0],)), np.float64)
    x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * a
    obs = Observation.from_batch(batch)
    fwd = jax.jit(lambda p, o, x, tt: model.apply({"params": p}, o, x, tt, method="forward_full"),
                  compiler_options=FAST)  # fmt: skip
    v = fwd(params, obs, jnp.asarray(x_t, jnp.float32), jnp.asarray(t, jnp.float32))
    m = fm  # padded steps carry loss unless the pipeline's flow_mask removed them (issue 16)
    want = np.sum(m * (np.asarray(v, np.float64) - (noise - a)) ** 2) / m.sum()
    np.testing.assert_allclose(float(loss), want, rtol=2e-4)
    assert float(metrics["flow"]) == float(loss)
    with pytest.raises(ValueError, match="no z_M sub-phases"):
        losses.stage_loss(policy, params, batch, rng, cfg.loss, losses.Phase(counterfactual=True), "plain")


def test_mask_mode_keeps_masked_image_slots(plain):
    """LA4VLA's la stage: the vision-free batch has no images; "mask" encodes keep every image slot with mask 0."""
    cfg, model, params = plain
    la = _cfg("baseline_la4vla.py:stage=la,variant=tiny")
    assert la.vision_free_images == "mask" and not la.data.vision and la.route == "plain"
    batch = _fake_batch(la)
    assert batch["image"] == {} and batch["image_mask"] == {}
    mc = model.config
    masked = train_lib.build_policy(la, model).encode(params, batch, vision=False)
    dropped = train_lib.build_policy(dataclasses.replace(la, vision_free_images="drop"), model).encode(
        params, batch, vision=False
    )
    n_img = mc.num_cameras * mc.tokens_per_image
    pm = np.asarray(masked.prefix_mask)
    assert pm.shape == (2, n_img + mc.max_token_len)
    assert not pm[:, :n_img].any()  # every image slot is there, masked
    np.testing.assert_array_equal(pm[:, n_img:], np.asarray(batch["tokenized_prompt_mask"]))
    assert np.asarray(dropped.prefix_mask).shape == (2, mc.max_token_len)
    # masked slots get zero attention weight, so the expert's output matches the drop encode up to RoPE positions:
    # positions count valid tokens only, so the two prefixes give the same velocity
    x = jax.random.normal(jax.random.key(1), batch["actions"].shape)
    t = jnp.full((2,), 0.4)
    v_m = model.apply({"params": params}, masked, x, t, method="velocity")
    v_d = model.apply({"params": params}, dropped, x, t, method="velocity")
    np.testing.assert_allclose(np.asarray(v_m), np.asarray(v_d), atol=2e-4, rtol=2e-4)


def test_forcevla_policy_reads_the_current_wrench():
    batch = {"wrench_slow": np.arange(2 * 2 * 5 * 8, dtype=np.float32).reshape(2, 2, 5, 8)}
    encode_kwargs = routes.get_route("forcevla").encode_kwargs
    w = np.asarray(encode_kwargs(batch)["wrench"])
    want = np.concatenate([batch["wrench_slow"][:, 0, -1, :6], batch["wrench_slow"][:, 1, -1, :6]], axis=1)
    np.testing.assert_array_equal(w, want)
    with pytest.raises(KeyError, match="wrench_slow"):
        encode_kwargs({})


# ------------------------------------------------------------------------------------------- RSS data
def test_rss_config_drops_prompts_in_training_only():
    cfg = _cfg("baseline_rss.py:tiny")
    assert cfg.data.prompt_dropout == 0.1 and cfg.guidance == 1.25 and cfg.route == "plain"
    n, s = 400, cfg.data.max_token_len
    null_t, null_m = fake_null_prompt(s)
    b = next(iter(make_dataset(cfg.data, global_batch=n, seed=4)))
    dropped = np.all(b["tokenized_prompt"] == null_t, 1) & np.all(b["tokenized_prompt_mask"] == null_m, 1)
    assert abs(int(dropped.sum()) - 0.1 * n) < 5 * np.sqrt(n * 0.1 * 0.9)  # binomial, 5 sd
    ref = next(iter(make_dataset(cfg.data.replace(prompt_dropout=0.0), global_batch=n, seed=4)))
    for k in ("tokenized_prompt", "tokenized_prompt_mask"):
        np.testing.assert_array_equal(b[k][~dropped], ref[k][~dropped])  # kept rows are untouched
    np.testing.assert_array_equal(b["actions"], ref["actions"])  # nothing else moves
    ev = next(iter(make_dataset(cfg.data, global_batch=64, seed=4, train=False)))
    ev_null = np.all(ev["tokenized_prompt"] == null_t, 1) & np.all(ev["tokenized_prompt_mask"] == null_m, 1)
    assert not np.any(ev_null)  # no dropout outside training


# ------------------------------------------------------------------------------------------- 2-step trainings
def _train(tmp_path, spec, *over):
    cfg = _cfg(spec, *SMOKE, *over)
    res = train_lib.train(cfg, tmp_path)
    assert res.step == 2
    return cfg, res


@pytest.mark.slow  # two tiny compiles, ~30 s on the shared 2-core CPU
@pytest.mark.parametrize("spec", ["baseline_pi05.py:tiny", "baseline_rss.py:tiny"])
def test_plain_baselines_train(tmp_path, spec):
    cfg, res = _train(tmp_path, spec)
    paths = _top(res.state.params)
    assert not any(p.startswith(("amc/", "force/")) or "/amc_xattn/" in p for p in paths)
    from amc_jax.training.checkpoints import load_params

    params, assets = load_params(tmp_path)
    assert assets["config"]["route"] == "plain" and assets["config"]["guidance"] == cfg.guidance
    assert _top(params) == paths


@pytest.mark.slow  # a tiny ForceVLA compile, ~20 s
def test_forcevla_baseline_trains_fusion(tmp_path):
    from amc_jax.training.checkpoints import load_params

    _train(tmp_path, "baseline_forcevla.py:tiny", "save_interval=1")  # checkpoints after steps 1 and 2
    before = flatten(load_params(tmp_path, step=1)[0])
    after = flatten(load_params(tmp_path, step=2)[0])
    fusion = [p for p in after if p.startswith("force/adapter/")]
    assert fusion and set(after) == set(before)
    moved = [p for p in fusion if not np.array_equal(after[p], before[p])]
    # step 2 updates the fusion (a never-routed MoE expert may keep a zero gradient, so not necessarily every leaf)
    assert len(moved) >= len(fusion) // 2, (len(moved), len(fusion))
    assert not np.array_equal(after["force/adapter/force_proj/kernel"], before["force/adapter/force_proj/kernel"])
    assert not np.array_equal(after["force/adapter/out_proj/kernel"], before["force/adapter/out_proj/kernel"])
    assert not any(p.startswith("amc/") or "/amc_xattn/" in p for p in after)


@pytest.mark.slow  # two tiny compiles, ~30 s
def test_la4vla_la_then_vla(tmp_path):
    la_dir, vla_dir = tmp_path / "la", tmp_path / "vla"
    la, res = _train(la_dir, "baseline_la4vla.py:stage=la,variant=tiny")
    assert la.stage == "zt" and la.vision_free_images == "mask"
    vla, res2 = _train(vla_dir, "baseline_la4vla.py:stage=vla,variant=tiny", f"init_from={la_dir}")
    assert vla.stage == "zm" and vla.data.vision
    assert _top(res.state.params) == _top(res2.state.params)


def test_plain_policy_and_current_wrench_refuse_bad_input():
    from amc_jax.nn import get_variant
    from amc_jax.nn.forcevla import current_wrench
    from amc_jax.nn.policy import PlainPolicy
    from amc_jax.nn.policy import PlainPrefix

    model = PlainPolicy(get_variant("tiny"))
    pre = PlainPrefix((jnp.zeros((1,)), jnp.zeros((1,))), jnp.ones((1, 3), bool))
    with pytest.raises(ValueError, match="z must be None"):
        model.apply({"params": {}}, pre, jnp.zeros((1, 50, 32)), jnp.ones((1,)), jnp.zeros((1, 2, 32)),
                    method="velocity")  # fmt: skip
    with pytest.raises(ValueError, match="amc_xattn=False"):
        PlainPolicy(get_variant("tiny", amc_xattn=True)).apply({"params": {}}, pre, method="encode")
    with unchecked(), pytest.raises(ValueError, match=r"\(B, 2, W, C >= 6\)"):
        current_wrench(jnp.zeros((2, 3, 5, 6)))
    with pytest.raises(ValueError, match="vision_free_images"):
        LinenPolicy(model, vision_free_images="blur")
