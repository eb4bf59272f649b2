"""LeRobotSource: episode selection, sample layout, prompts, cameras, labels and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.conventions import CAMERA_SLOTS
from amc_jax.conventions import StateLayout
from amc_jax.data import chunks
from amc_jax.data import labels as labels_lib
from amc_jax.data.source import LeRobotSource
from tests.data.conftest import MemoryDataset
from tests.data.conftest import random_labels


def test_selects_train_split_and_families(dataset):
    src = LeRobotSource(dataset)
    assert len(src) == 12 + 60 + 7 + 25  # episode 3 is ood
    assert set(src.frames) == set(range(0, 79)) | set(range(109, 134))
    assert len(LeRobotSource(dataset, splits=("ood",))) == 30
    assert len(LeRobotSource(dataset, families=("atomic",))) == 19
    assert len(LeRobotSource(dataset, splits=None)) == dataset.num_frames
    with pytest.raises(ValueError, match="no episodes"):
        LeRobotSource(dataset, families=("plug",))  # the only plug episode is ood


def test_sample_layout(dataset):
    src = LeRobotSource(dataset)
    x = src[20]
    f = int(src.frames[20])
    assert x["frame_index"] == f and x["episode_index"] == 1
    assert set(x["image"]) == set(CAMERA_SLOTS) and all(bool(v) for v in x["image_mask"].values())
    assert x["image"]["base_0_rgb"].shape == (12, 16, 3) and x["image"]["base_0_rgb"].dtype == np.uint8
    assert x["image"]["base_0_rgb"][0, 0, 0] == f % 251
    assert x["image"]["right_wrist_0_rgb"][0, 0, 1] == 100  # slot -> dataset key mapping kept
    assert x["state"].shape == (32,) and x["state"].dtype == np.float32
    np.testing.assert_array_equal(x["state"][:16], dataset.column("observation.state")[f])
    np.testing.assert_array_equal(x["state"][16:], 0.0)
    assert x["actions"].shape == (50, 32) and x["action_is_pad"].shape == (50,)
    lo, hi = dataset.episode_bounds(1)
    ref, pad = chunks.action_chunks(dataset.column("action"), dataset.column("observation.state"), np.array([f]), lo,
                                    hi, 50, StateLayout.from_dims(16).delta_mask())  # fmt: skip
    np.testing.assert_array_equal(x["actions"], ref[0])
    np.testing.assert_array_equal(x["action_is_pad"], pad[0])
    assert x["wrench_slow"].shape == (2, 120, 22) and x["slow_valid"].shape == (2, 120)
    assert x["wrench_fast_all"].shape == (5, 2, 40, 22) and x["fast_valid_all"].shape == (5, 2, 40)
    np.testing.assert_array_equal(x["fast_valid_all"][:, 0].sum(-1), [0, 40, 40, 40, 40])
    assert x["label_kind"].shape == (2,) and (x["label_kind"] == 0).all()  # no sidecar: unlabeled


def test_prompt_sources(dataset):
    src = LeRobotSource(dataset)
    sub = dataset.column("subtask_index")
    for i in (0, 5, 10, 14):
        f = int(src.frames[i])
        ep = int(src[i]["episode_index"])
        want = dataset.subtasks[sub[f]] or f"task of episode {ep}"  # an empty subtask falls back to the task text
        assert src[i]["prompt"] == want
    by_task = LeRobotSource(dataset, prompt_source="task")
    assert by_task[30]["prompt"] == "task of episode 1"  # a fruit episode: its task text
    assert by_task[5]["prompt"] == src[5]["prompt"] == "open the drawer"  # atomic episode 0: its atomic prompt
    with pytest.raises(ValueError, match="prompt_source"):
        LeRobotSource(dataset, prompt_source="caption")


def test_prompt_read_lazily_without_subtask_table(dataset):
    dataset.subtasks = None  # a reader without a subtask table: frame(i, keys=["subtask"]) is used
    src = LeRobotSource(dataset)
    assert src[5]["prompt"] == "open the drawer"


def test_missing_cameras_and_vision_off():
    ds = MemoryDataset([20], ["train"], ["fruit"], image_keys=("observation.images.base",))
    with pytest.raises(ValueError, match="not in the dataset"):  # the default map names two cameras it lacks
        LeRobotSource(ds)
    src = LeRobotSource(ds, camera_map={"base": "observation.images.base", "left_wrist": None, "right_wrist": None})
    x = src[3]
    assert set(x["image"]) == {"base_0_rgb"}
    assert x["image_mask"] == {"base_0_rgb": True, "left_wrist_0_rgb": False, "right_wrist_0_rgb": False}
    custom = LeRobotSource(ds, camera_map=(("right_wrist_0_rgb", "observation.images.base"),))
    assert set(custom[0]["image"]) == {"right_wrist_0_rgb"} and not custom[0]["image_mask"]["base_0_rgb"]
    ds.image_reads = 0
    off = LeRobotSource(ds, with_images=False)
    y = off[3]
    assert y["image"] == {} and not any(y["image_mask"].values()) and ds.image_reads == 0
    with pytest.raises(KeyError, match="unknown slot 'top'"):
        LeRobotSource(ds, camera_map=(("top", "observation.images.base"),))


def test_labels_pass_through(dataset):
    labels = labels_lib.ArrayLabels(random_labels(dataset.num_frames, seed=3))
    src = LeRobotSource(dataset, labels=labels)
    f = int(src.frames[40])
    np.testing.assert_array_equal(src[40]["label_kind"], labels.column("label_kind")[f])
    np.testing.assert_array_equal(src[40]["label_weights"], labels.column("label_weights")[f])
    np.testing.assert_array_equal(src[40]["label_atoms"], [[-1, -1], [-1, -1]])  # absent optional field: fill
    with pytest.raises(ValueError, match="label source has 5 frames"):
        LeRobotSource(dataset, labels=labels_lib.NoLabels(5))


def test_clear_errors_for_missing_keys_and_shapes(dataset):
    with pytest.raises(KeyError, match="no feature 'observation.effort'"):
        LeRobotSource(dataset, state_key="observation.effort")
    with pytest.raises(KeyError, match="wrench_key=None"):
        LeRobotSource(dataset, wrench_key="observation.ft")
    dataset._cols["observation.wrench"] = np.zeros((dataset.num_frames, 4, 6), np.float32)
    with pytest.raises(ValueError, match=r"'observation.wrench'.*4-D"):
        LeRobotSource(dataset)
    dataset._cols["observation.wrench"] = np.zeros((dataset.num_frames, 4, 3, 6), np.float32)
    with pytest.raises(ValueError, match=r"expected shape \(N, 4, 2, 6\), found \(134, 4, 3, 6\)"):
        LeRobotSource(dataset)
    with pytest.raises(IndexError, match="out of range"):
        LeRobotSource(dataset, wrench_key=None)[10_000]


def test_label_array_validation():
    with pytest.raises(KeyError, match="label_weights"):
        labels_lib.ArrayLabels({"label_kind": np.zeros((4, 2), np.int32)})
    with pytest.raises(ValueError, match=r"'label_weights': expected shape \(4, 2, 13\), found \(4, 2, 12\)"):
        labels_lib.ArrayLabels({"label_kind": np.zeros((4, 2)), "label_weights": np.zeros((4, 2, 12))})
    with pytest.raises(ValueError, match="label_kind values"):
        labels_lib.ArrayLabels({"label_kind": np.full((4, 2), 7), "label_weights": np.zeros((4, 2, 13))})


def test_label_sidecar_files(tmp_path):
    arrays = random_labels(9, seed=1)
    side = tmp_path / "amc_labels"
    side.mkdir()
    np.savez(side / "labels.npz", **arrays)
    got = labels_lib.load_labels(tmp_path, 9)
    np.testing.assert_array_equal(got.get(4)["label_kind"], arrays["label_kind"][4])
    with pytest.raises(ValueError, match="9 frames, the dataset has 10"):
        labels_lib.load_labels(tmp_path, 10)
    with pytest.raises(FileNotFoundError, match="python -m amc_jax.labels"):
        labels_lib.load_labels(tmp_path / "nothing", 9)


def test_label_sidecar_parquet_with_aliases(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = random_labels(6, seed=4)
    side = tmp_path / "amc_labels"
    side.mkdir()
    order = np.array([3, 0, 5, 1, 4, 2])  # rows out of order: the index column restores global order
    table = pa.table({
        "index": order,
        "kind": [arrays["label_kind"][i].tolist() for i in order],
        "weights": [arrays["label_weights"][i].tolist() for i in order],
    })  # fmt: skip
    pq.write_table(table, side / "part-0.parquet")
    got = labels_lib.load_labels(side, 6)
    for i in range(6):
        np.testing.assert_array_equal(got.get(i)["label_kind"], arrays["label_kind"][i])
        np.testing.assert_allclose(got.get(i)["label_weights"], arrays["label_weights"][i])


def test_sidecar_written_by_the_labels_package(tmp_path):
    sidecar = pytest.importorskip("amc_jax.labels.sidecar")
    n = 11
    arrays = sidecar.empty_fields(n)
    arrays.update(random_labels(n, seed=6))
    arrays["label_atoms"][:, 0] = [3, -1]
    arrays["index"] = np.arange(n)
    arrays["episode_index"] = np.zeros(n, np.int64)
    arrays["frame_index"] = np.arange(n)
    sidecar.write_sidecar(tmp_path / "amc_labels", dict(arrays), {"note": "test"})
    got = labels_lib.load_labels(tmp_path, n)
    for i in (0, 7):
        x = got.get(i)
        np.testing.assert_array_equal(x["label_kind"], arrays["label_kind"][i])
        np.testing.assert_allclose(x["label_weights"], arrays["label_weights"][i])
        np.testing.assert_array_equal(x["label_atoms"][0], [3, -1])
        assert set(x) == set(labels_lib.LABEL_FIELDS)


def test_label_prompts(dataset):
    from amc_jax.atoms import ATOM_INDEX
    from amc_jax.data.source import label_prompt

    def lab(kinds, atoms):
        return {"label_kind": np.array(kinds), "label_atoms": np.array(atoms)}

    up, left = ATOM_INDEX["+z"], ATOM_INDEX["+y"]
    assert label_prompt(lab([1, 0], [[up, -1], [-1, -1]])) == "move the right arm up"
    assert label_prompt(lab([2, 1], [[up, left], [ATOM_INDEX["-x"], -1]])) == (
        "move the right arm left and move the right arm up and move the left arm backward"  # a dual in atom order
    )
    assert label_prompt(lab([4, 1], [[12, -1], [up, -1]])) == "move the left arm up"  # a holding arm stays unnamed
    assert label_prompt(lab([4, 4], [[12, -1], [12, -1]])) == "hold the right arm still and hold the left arm still"
    assert label_prompt(lab([3, 0], [[-1, -1], [-1, -1]])) == ""
    # name_holding_arms (the authors' template): a holding arm is named beside a moving one, in arm order
    hold = "hold the right arm still and move the left arm up"
    assert label_prompt(lab([4, 1], [[12, -1], [up, -1]]), name_holding_arms=True) == hold
    assert label_prompt(lab([1, 4], [[up, -1], [12, -1]]), name_holding_arms=True) == (
        "move the right arm up and hold the left arm still"
    )
    assert label_prompt(lab([4, 3], [[12, -1], [-1, -1]]), name_holding_arms=True) == "hold the right arm still"
    assert label_prompt(lab([4, 4], [[12, -1], [12, -1]]), name_holding_arms=True) == (
        label_prompt(lab([4, 4], [[12, -1], [12, -1]]))  # nothing moves: the same either way
    )
    assert label_prompt(lab([3, 0], [[-1, -1], [-1, -1]]), name_holding_arms=True) == ""
    n = dataset.num_frames
    arrays = {"label_kind": np.zeros((n, 2), np.int32), "label_weights": np.zeros((n, 2, 13), np.float32),
              "label_atoms": np.full((n, 2, 2), -1, np.int32)}  # fmt: skip
    arrays["label_kind"][20] = [1, 0]
    arrays["label_atoms"][20, 0, 0] = up
    src = LeRobotSource(dataset, labels=labels_lib.ArrayLabels(arrays), prompt_source="label")
    assert src[20]["prompt"] == "move the right arm up"
    assert src[21]["prompt"] == LeRobotSource(dataset)[21]["prompt"]  # unlabeled: the subtask text
    arrays["label_kind"][22] = [4, 1]
    arrays["label_atoms"][22, :, 0] = [12, up]
    named = LeRobotSource(dataset, labels=labels_lib.ArrayLabels(arrays), prompt_source="label", name_holding_arms=True)
    assert (src[22]["prompt"], named[22]["prompt"]) == ("move the left arm up", hold)
    assert named[20]["prompt"] == "move the right arm up"  # the left arm of row 20 carries no label: not named


def test_unmapped_camera_is_an_error_whose_printed_map_set_accepts():
    """Cameras named otherwise (`top`, `wrist_left`): an error (not zero images) that prints a map in the form
    `--set data.camera_map=` accepts; pasting it trains on the dataset's own cameras."""
    import re

    from amc_jax.config import apply_overrides
    from amc_jax.data import DataConfig

    ds = MemoryDataset(
        [20], ["train"], ["fruit"], image_keys=("observation.images.top", "observation.images.wrist_left")
    )
    with pytest.raises(ValueError, match="not in the dataset") as e:
        LeRobotSource(ds)
    msg = str(e.value)
    assert "observation.images.top" in msg and "None" in msg
    value = re.search(r'--set "data\.camera_map=(\{.*?\})"', msg).group(1)
    cfg = apply_overrides(DataConfig(dataset="x"), [f"camera_map={value}"])
    top, wrist = "observation.images.top", "observation.images.wrist_left"
    assert cfg.camera_map == (("base_0_rgb", top), ("left_wrist_0_rgb", wrist), ("right_wrist_0_rgb", None))
    x = LeRobotSource(ds, camera_map=cfg.camera_map)[2]
    assert x["image_mask"] == {"base_0_rgb": True, "left_wrist_0_rgb": True, "right_wrist_0_rgb": False}
    # the pairs form and view names as slots are accepted too; a camera the map names must exist
    pairs = apply_overrides(DataConfig(dataset="x"), ['camera_map=[["base", "observation.images.top"]]'])
    assert pairs.camera_map == (("base_0_rgb", "observation.images.top"),)
    with pytest.raises(ValueError, match="wrist_right"):
        LeRobotSource(ds, camera_map={"right_wrist": "observation.images.wrist_right"})
