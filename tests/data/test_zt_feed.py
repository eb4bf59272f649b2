"""What z_T is fed (paper Sec. "Vision-Free Atomic Grounding", SPEC section 3): on a simulated dataset with its FK
label sidecar, the default z_T pipeline (configs/zt.py) yields only rows where an arm has an atomic label (single,
dual, hold), each with exactly the templated atomic prompt of its own label; `zt_prompt=subtask` keeps the earlier
feed (every row, native subtask text) for comparison."""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.data import compute_norm_stats
from amc_jax.data import make_dataset
from amc_jax.data.labels import load_labels
from amc_jax.data.source import label_prompt

ATOMIC_KINDS = (1, 2, 4)


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    from amc_jax.labels.cli import main as labels_main
    from amc_jax.lerobot import LeRobotDataset
    from amc_jax.sim.generate import generate
    from amc_jax.sim.generate import make_jobs

    root = tmp_path_factory.mktemp("zt_feed") / "ds"
    jobs = make_jobs(["atomic", "fruit"], {"atomic": 2, "fruit": 1}, {}, seed=0, image_size=(24, 24), render=False)
    generate(root, jobs, progress_bar=False)
    assert labels_main(["--dataset", str(root), "--no-progress", "--batch", "64"]) == 0
    compute_norm_stats(LeRobotDataset(str(root)), splits=("train",), progress=False).save(root / "amc_norm_stats.json")
    return root


def _rows(cfg):
    import dataclasses

    from amc_jax.data.loader import _default_tokenizer

    data = dataclasses.replace(cfg.data, read_threads=1, read_buffer=4)
    tok = _default_tokenizer(data)()
    it = make_dataset(data, split="train", seed=0, global_batch=16, train=False, num_epochs=1, shard_index=0,
                      shard_count=1, drop_remainder=False)  # fmt: skip
    return [b for b in it], tok


@pytest.mark.slow
def test_zt_batches_hold_only_atomic_rows_with_their_label_prompt(sim_root):
    from amc_jax.config import load_config
    from amc_jax.lerobot import LeRobotDataset

    cfg = load_config(f"configs/zt.py:tiny,dataset={sim_root}")
    assert cfg.data.prompt_source == "label" and cfg.data.row_label_kinds == ATOMIC_KINDS and not cfg.data.vision
    ds = LeRobotDataset(str(sim_root))
    labels = load_labels(sim_root, ds.num_frames)
    kind = labels.column("label_kind")
    family = {}
    for e in range(ds.num_episodes):
        a, b = ds.episode_bounds(e)
        family.update({f: ds.episode_meta(e)["family"] for f in range(a, b)})
    want = {f for f in range(ds.num_frames) if np.isin(kind[f], ATOMIC_KINDS).any()}
    assert 0 < len(want) < ds.num_frames  # the filter has something to drop (none / drop rows of the fruit episode)

    batches, tok = _rows(cfg)
    seen = []
    for b in batches:
        assert "base_0_rgb" not in b["image"]  # vision withheld
        for i, f in enumerate(b["frame_index"]):
            f = int(f)
            seen.append(f)
            assert np.isin(b["label_kind"][i], ATOMIC_KINDS).any(), (f, b["label_kind"][i])
            prompt = label_prompt(labels.get(f))
            assert prompt and ("move" in prompt or "hold" in prompt or "wrist" in prompt)
            tokens, mask = tok.tokenize(prompt, b["state"][i][:16])
            np.testing.assert_array_equal(b["tokenized_prompt"][i], tokens)
            np.testing.assert_array_equal(b["tokenized_prompt_mask"][i], mask)
    assert sorted(seen) == sorted(want)  # every atomic-labelled training row, once, and nothing else
    assert any(family[f] == "fruit" for f in seen)  # task-episode rows with an atomic label keep z_T company

    old = load_config(f"configs/zt.py:tiny,dataset={sim_root},zt_prompt=subtask")
    assert old.data.prompt_source == "subtask" and old.data.row_label_kinds is None
    batches, tok = _rows(old)
    frames = [int(f) for b in batches for f in b["frame_index"]]
    assert sorted(frames) == list(range(ds.num_frames))  # no filter
    subtask = {int(f): str(s) for f, s in zip(range(ds.num_frames), ds.column("subtask_index"))}
    names = ds.subtasks
    b = batches[0]
    for i, f in enumerate(b["frame_index"][:4]):
        tokens, _ = tok.tokenize(names[int(subtask[int(f)])], b["state"][i][:16])
        np.testing.assert_array_equal(b["tokenized_prompt"][i], tokens)


def test_row_filter_needs_labels_and_valid_kinds(tmp_path):
    from amc_jax.data import DataConfig

    with pytest.raises(ValueError, match="row_label_kinds"):
        DataConfig(dataset="x", row_label_kinds=(7,))
    with pytest.raises(ValueError, match="row_label_kinds"):
        DataConfig(dataset="x", row_label_kinds=())
    assert DataConfig(dataset="x", row_label_kinds=[1, 4]).row_label_kinds == (1, 4)


def test_source_row_filter_keeps_exactly_the_labelled_rows(dataset):
    from amc_jax.data.labels import ArrayLabels
    from amc_jax.data.source import LeRobotSource
    from tests.data.conftest import random_labels

    arrays = random_labels(dataset.num_frames, seed=3)
    every = LeRobotSource(dataset, labels=ArrayLabels(arrays))
    src = LeRobotSource(dataset, labels=ArrayLabels(arrays), row_label_kinds=(1, 2), prompt_source="label")
    keep = [int(f) for f in every.frames if np.isin(arrays["label_kind"][f], (1, 2)).any()]
    assert 0 < len(keep) < len(every)
    assert [int(f) for f in src.frames] == keep
    for i in range(len(src)):
        x = src[i]
        assert np.isin(x["label_kind"], (1, 2)).any() and x["frame_index"] == keep[i]
    with pytest.raises(ValueError, match="no labels"):
        LeRobotSource(dataset, row_label_kinds=(1,))
    none = {**arrays, "label_kind": np.zeros_like(arrays["label_kind"])}
    with pytest.raises(ValueError, match="no frame"):
        LeRobotSource(dataset, labels=ArrayLabels(none), row_label_kinds=(1,))


def test_label_prompt_names_a_dual_in_atom_order():
    """A dual's two atoms are worded in atom order whatever their FK probability order, as the simulation's atomic
    episodes (`amc_jax.sim.tasks.atomic.arm_prompt` of a sorted pair) and the steering protocol word them."""
    from amc_jax.atoms import ATOM_INDEX
    from amc_jax.eval.steering import mode_prompt
    from amc_jax.sim.tasks.atomic import episode_prompt

    up, left, back = ATOM_INDEX["+z"], ATOM_INDEX["+y"], ATOM_INDEX["-x"]
    for order in ([up, left], [left, up]):
        lab = {"label_kind": np.array([2, 1]), "label_atoms": np.array([order, [back, -1]])}
        assert label_prompt(lab) == episode_prompt({"right": sorted(order), "left": [back]})
        assert label_prompt(lab) == mode_prompt(0, sorted(order)) + " and " + mode_prompt(1, [back])


def test_too_few_labelled_rows_says_they_are_the_labelled_rows(dataset):
    """z_T on data with little atomic motion: the 'fewer than one batch' error names the label filter."""
    from amc_jax.data.labels import ArrayLabels
    from amc_jax.data.loader import labelled_rows_note
    from amc_jax.data.source import LeRobotSource
    from tests.data.conftest import random_labels

    arrays = random_labels(dataset.num_frames, seed=3)
    kind = np.zeros_like(arrays["label_kind"])
    kind[:3, 0] = 1
    src = LeRobotSource(dataset, labels=ArrayLabels({**arrays, "label_kind": kind}), row_label_kinds=ATOMIC_KINDS)
    note = labelled_rows_note(src)
    assert len(src) == 3 and f"3 of the split's {len(LeRobotSource(dataset))} frames" in note
    assert "data.row_label_kinds=(1, 2, 4) (single, dual, hold)" in note and "atomic motion" in note
    assert labelled_rows_note(LeRobotSource(dataset)) == ""  # an unfiltered source: nothing to add
    with pytest.raises(ValueError, match="no atomic motion"):
        LeRobotSource(dataset, labels=ArrayLabels({**arrays, "label_kind": 0 * kind}), row_label_kinds=ATOMIC_KINDS)


def test_make_dataset_error_on_too_few_labelled_rows(dataset, tokenizer, monkeypatch):
    from amc_jax.data import DataConfig
    from amc_jax.data import loader
    from amc_jax.data import norm
    from amc_jax.data.labels import ArrayLabels
    from tests.data.conftest import random_labels

    arrays = random_labels(dataset.num_frames, seed=3)
    kind = np.zeros_like(arrays["label_kind"])
    kind[:3, 0] = 1
    monkeypatch.setattr(loader.labels_lib, "load_labels", lambda side, n: ArrayLabels({**arrays, "label_kind": kind}))
    cfg = DataConfig(dataset="/nonexistent", labels="/side", image_size=(16, 16), max_token_len=48, read_threads=1,
                     read_buffer=2, row_label_kinds=ATOMIC_KINDS)  # fmt: skip
    with pytest.raises(ValueError, match=r"fewer than one batch of 8: these are the rows where an arm has an FK label"):
        make_dataset(cfg, dataset=dataset, norm_stats=norm.compute_norm_stats(dataset), tokenizer=tokenizer, seed=0,
                     global_batch=8, shard_index=0, shard_count=1)  # fmt: skip


@pytest.mark.slow
def test_name_holding_arms_reaches_the_source_and_the_teacher_view(sim_root):
    """`data.name_holding_arms` (--set data.name_holding_arms=true) reaches the source through make_source, and the
    z_M teacher's and the grounding probe's views of z_T keep it, so the teacher is read in the wording z_T learned."""
    from amc_jax.config import load_config
    from amc_jax.data.loader import make_source
    from amc_jax.eval.grounding import view_data_config
    from amc_jax.training.teacher import teacher_data_config

    cfg = load_config(f"configs/zt.py:tiny,dataset={sim_root}", ["data.name_holding_arms=true"])
    assert cfg.data.name_holding_arms
    assert teacher_data_config(cfg.data, ATOMIC_KINDS).name_holding_arms
    assert view_data_config(cfg.data, "zt").name_holding_arms
    named, plain = make_source(cfg.data), make_source(cfg.data.replace(name_holding_arms=False))
    labels = load_labels(sim_root, int(named.dataset.num_frames))
    kinds = labels.column("label_kind")[named.frames]
    # rows where one arm moves (single / dual) and the other holds: only there do the two wordings differ
    mixed = np.flatnonzero((np.isin(kinds, (1, 2)).any(-1)) & (kinds == 4).any(-1))
    assert mixed.size > 0
    for i in mixed[:20]:
        a, b = named.prompt(int(i)), plain.prompt(int(i))
        assert a != b and "hold the" in a and "hold the" not in b and b in a.replace(" and hold the left arm still", "")
