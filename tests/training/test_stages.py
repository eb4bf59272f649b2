"""Tests of amc_jax.training.stages: every leaf in exactly one group, stage masks freeze exactly the intended leaves
(checked against an independent path classifier), counts, schedules, and that an optax partition with the mask
leaves frozen leaves untouched."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

from amc_jax.nn import get_variant
from amc_jax.nn.policy import model_from_config
from amc_jax.nn.policy import policy_param_shapes
from amc_jax.training import stages


@pytest.fixture(scope="module")
def shapes():
    return policy_param_shapes(model_from_config(get_variant("tiny")))


def _classify(path: str) -> str:
    """Independent of the regexes: split the path and decide by components."""
    parts = path.split("/")
    if parts[0] == "amc":
        return "codebook" if parts[1:] == ["codebook"] else "atomic"
    if parts[0] == "force":
        return {"encoder": "force_encoder", "adapter": "force_adapter", "predictor": "force_predictor"}[parts[1]]
    if parts[0] in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"):
        return "action_expert"
    assert parts[0] == "PaliGemma", path
    if parts[1] == "img":
        return "vlm"
    if parts[1:3] == ["llm", "layers"] and parts[3] == "amc_xattn":
        return "atomic"
    return "action_expert" if any(p.endswith("_1") for p in parts[2:]) else "vlm"


EXPECTED = {
    "zt": {"vlm", "action_expert", "atomic", "codebook"},
    "zm": {"vlm", "action_expert", "atomic"},
    "b1": {"force_encoder", "force_predictor"},
    "b2": {"action_expert", "force_adapter"},
}


def _flat(tree):
    return {"/".join(k): v for k, v in traverse_util.flatten_dict(tree).items()}


def test_every_leaf_in_exactly_one_group(shapes):
    flat = _flat(shapes)
    for path in flat:
        assert stages.group_of(path) == _classify(path), path
    groups = stages.leaves_by_group(shapes)
    assert sum(len(v) for v in groups.values()) == len(flat)
    assert all(groups[g] for g in stages.GROUPS), "every group is populated in the AMC policy"
    # spot checks of names the rest of the code relies on
    assert stages.group_of("amc/codebook") == "codebook"
    assert stages.group_of("amc/queries") == "atomic"
    assert stages.group_of("PaliGemma/llm/layers/amc_xattn/out/kernel") == "atomic"
    assert stages.group_of("PaliGemma/llm/layers/attn/q_einsum_1/w") == "action_expert"
    assert stages.group_of("PaliGemma/llm/layers/attn/q_einsum/w") == "vlm"
    assert stages.group_of("PaliGemma/llm/final_norm_1/Dense_0/kernel") == "action_expert"
    assert stages.group_of("PaliGemma/llm/embedder/input_embedding") == "vlm"
    # a Dense_1 inside SigLIP is not the action expert
    assert stages.group_of("PaliGemma/img/Transformer/encoderblock/MlpBlock_0/Dense_1/kernel") == "vlm"


def test_unknown_leaf_is_an_error():
    with pytest.raises(ValueError, match="exactly one"):
        stages.group_of("mystery/kernel")
    with pytest.raises(ValueError, match="exactly one"):
        stages.count_by_group({"foo": {"w": jnp.zeros(3)}})


@pytest.mark.parametrize("stage", ["zt", "zm", "b1", "b2"])
def test_stage_masks_freeze_exactly_the_intended_leaves(shapes, stage):
    mask = _flat(stages.trainable_mask(shapes, stage))
    assert set(mask) == set(_flat(shapes))
    for path, trainable in mask.items():
        assert trainable == (_classify(path) in EXPECTED[stage]), (stage, path)
    counts = stages.count_by_stage(shapes)[stage]
    flat = _flat(shapes)
    n_train = sum(int(np.prod(flat[p].shape)) for p, t in mask.items() if t)
    assert counts["trainable"] == n_train
    assert counts["trainable"] + counts["frozen"] == sum(int(np.prod(x.shape)) for x in flat.values())


def test_paper_freezing_rules(shapes):
    m = {s: _flat(stages.trainable_mask(shapes, s)) for s in stages.STAGES}
    assert m["zt"]["amc/codebook"] and not m["zm"]["amc/codebook"]  # codebooks freeze after z_T
    for p in ("amc/queries", "PaliGemma/llm/layers/amc_xattn/q/kernel", "force/encoder/tokenize/kernel"):
        assert not m["b2"][p], p  # frozen in B2
    assert m["b2"]["force/adapter/w_o/kernel"] and m["b2"]["action_out_proj/kernel"]
    assert not m["b1"]["action_out_proj/kernel"] and m["b1"]["force/predictor/readout/kernel"]
    assert not any(v for k, v in m["zm"].items() if k.startswith("force/"))


def test_count_by_group_sums(shapes):
    counts = stages.count_by_group(shapes)
    total = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))
    assert sum(counts.values()) == total
    assert counts["codebook"] == 2 * 13 * 32  # tiny latent width


def test_stage_table():
    zt, zm, b1, b2 = (stages.STAGES[s] for s in ("zt", "zm", "b1", "b2"))
    assert (zt.steps, zt.lr_peak, zt.lr_min, zt.warmup_steps, zt.images) == (25_000, 2.5e-5, 2.5e-6, 1000, "drop")
    assert (zm.steps, zm.lr_peak, zm.lr_min, zm.warmup_steps, zm.images) == (25_000, 2.5e-5, 2.5e-6, 1000, "full")
    assert (b1.steps, b1.lr_peak, b1.lr_min, b1.warmup_steps) == (5_000, 1e-4, 1e-5, 300)
    assert (b2.steps, b2.lr_peak, b2.lr_min, b2.warmup_steps) == (5_000, 5e-6, 1e-6, 200)
    assert stages.ZM_STEPS_FORCE_RECIPE == 20_000
    assert all(s.batch_size == 256 for s in stages.STAGES.values())
    with pytest.raises(ValueError, match="unknown groups"):
        stages.StageConfig("x", ("vision",), 10, 1e-4, 1e-5, 1)
    with pytest.raises(ValueError, match="warmup"):
        stages.StageConfig("x", ("vlm",), 10, 1e-4, 1e-5, 10)
    with pytest.raises(KeyError, match="known"):
        stages.get_stage("zz")


def test_optax_partition_with_the_mask_freezes_leaves():
    params = {
        "amc": {"codebook": jnp.ones((2, 13, 4)), "queries": jnp.ones((4, 8))},
        "action_in_proj": {"kernel": jnp.ones((3, 8))},
        "PaliGemma": {"img": {"w": jnp.ones(5)}},
    }
    mask = stages.trainable_mask(params, "zm")
    labels = jax.tree.map(lambda t: "train" if t else "freeze", mask)
    tx = optax.partition({"train": optax.adamw(1e-1, weight_decay=0.1), "freeze": optax.set_to_zero()}, labels)
    grads = jax.tree.map(jnp.ones_like, params)
    upd, _ = tx.update(grads, tx.init(params), params)
    new = optax.apply_updates(params, upd)
    np.testing.assert_array_equal(new["amc"]["codebook"], params["amc"]["codebook"])
    assert not np.allclose(new["amc"]["queries"], params["amc"]["queries"])
    assert not np.allclose(new["PaliGemma"]["img"]["w"], params["PaliGemma"]["img"]["w"])
