"""LeRobot v3.0 writer/reader: exact round trip (png), close round trip and timestamp lookup (video, AV1 and h264),
file rollover, stats over the train split, a dataset written the way a user would (other camera names, no
wrench, no subtasks), and clear errors for broken datasets."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pyarrow.parquet as pq
import pytest

from amc_jax.lerobot import DatasetFormatError
from amc_jax.lerobot import DatasetWriter
from amc_jax.lerobot import EpisodeData
from amc_jax.lerobot import LeRobotDataset
from amc_jax.lerobot import write_dataset

H, W = 24, 32


def _smooth_images(rng, n, base):
    """Frames that video codecs keep nearly intact; frame k's brightness encodes k so lookups can be checked."""
    yy, xx = np.mgrid[0:H, 0:W]
    out = np.empty((n, H, W, 3), np.uint8)
    for k in range(n):
        level = (base + 7 * k) % 200 + 20
        out[k, ..., 0] = level
        out[k, ..., 1] = (xx * 4 + level // 2) % 256
        out[k, ..., 2] = (yy * 6) % 256
    return out


def _episodes(
    n_eps=4,
    seed=0,
    cams=("observation.images.base", "observation.images.left_wrist"),
    wrench=True,
    subtasks=True,
    ood_from=3,
):
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n_eps):
        T = int(rng.integers(5, 12))
        frames = {
            "observation.state": rng.normal(size=(T, 16)).astype(np.float32),
            "action": rng.normal(size=(T, 32)).astype(np.float32),
        }
        if wrench:
            frames["observation.wrench"] = rng.normal(size=(T, 4, 2, 6)).astype(np.float32)
        for c, cam in enumerate(cams):
            frames[cam] = _smooth_images(rng, T, base=40 * e + 13 * c)
        sub = [f"subtask {e % 2} part {t // 4}" for t in range(T)] if subtasks else None
        eps.append(
            EpisodeData(
                frames=frames,
                task=f"task {e % 3}",
                subtasks=sub,
                split="train" if e < ood_from else "ood",
                meta={"family": "atomic", "layout": {"seed": e}},
            )
        )
    return eps


def _check_numeric_roundtrip(ds, eps):
    cat = {k: np.concatenate([ep.frames[k] for ep in eps]) for k in eps[0].frames if eps[0].frames[k].dtype != np.uint8}
    for k, v in cat.items():
        np.testing.assert_array_equal(ds.column(k), v)
    start = 0
    for e, ep in enumerate(eps):
        assert ds.episode_bounds(e) == (start, start + ep.length)
        meta = ds.episode_meta(e)
        assert meta["tasks"] == [ep.task] and meta["length"] == ep.length and meta["split"] == ep.split
        assert meta["family"] == "atomic" and json.loads(meta["layout"]) == {"seed": e}
        for t in (0, ep.length - 1):
            fr = ds.frame(start + t)
            assert fr["task"] == ep.task
            assert fr["subtask"] == (ep.subtasks[t] if ep.subtasks is not None else ep.task)
            assert fr["frame_index"] == t and fr["episode_index"] == e and fr["index"] == start + t
            assert fr["timestamp"] == pytest.approx(t / 30)
            np.testing.assert_array_equal(fr["observation.state"], ep.frames["observation.state"][t])
        start += ep.length
    assert ds.num_frames == start and ds.num_episodes == len(eps)


def test_png_roundtrip_is_exact_and_layout_is_v3(tmp_path):
    eps = _episodes()
    root = write_dataset(tmp_path / "ds", eps, fps=30, image_mode="png")
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    assert info["total_episodes"] == 4 and info["total_frames"] == sum(e.length for e in eps)
    assert info["splits"] == {"train": "0:3", "ood": "3:4"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["features"]["observation.wrench"]["shape"] == [4, 2, 6]
    assert info["features"]["observation.images.base"] == {
        "dtype": "image",
        "shape": [H, W, 3],
        "names": ["height", "width", "channels"],
    }
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index", "subtask_index"):
        assert k in info["features"]
    for rel in (
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/subtasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
    ):
        assert (root / rel).exists(), rel
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert tasks.column("task").to_pylist() == ["task 0", "task 1", "task 2"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    ep_cols = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").column_names
    for k in (
        "episode_index",
        "tasks",
        "length",
        "dataset_from_index",
        "dataset_to_index",
        "data/chunk_index",
        "data/file_index",
        "meta/episodes/chunk_index",
        "meta/episodes/file_index",
    ):
        assert k in ep_cols

    ds = LeRobotDataset(root)
    _check_numeric_roundtrip(ds, eps)
    allimg = np.concatenate([ep.frames["observation.images.left_wrist"] for ep in eps])
    idx = np.array([len(allimg) - 1, 0, 7, 3])
    np.testing.assert_array_equal(ds.images("observation.images.left_wrist", idx), allimg[idx])
    fr = ds.frame(5)
    assert fr["observation.images.base"].dtype == np.uint8 and fr["observation.images.base"].shape == (H, W, 3)
    assert ds.missing_amc_features() == [
        "observation.images.right_wrist (optional: map another camera to the slot with data.camera_map, or declare it "
        "absent (None))"
    ]
    assert ds.missing_amc_features(optional=False) == []
    # shape-(1,) features are scalars per frame (LeRobot convention); texts are lists indexed by their index
    assert ds.column("subtask_index").shape == (ds.num_frames,) and ds.column("task_index").shape == (ds.num_frames,)
    assert ds.tasks == ["task 0", "task 1", "task 2"]
    assert ds.subtasks[int(ds.column("subtask_index")[5])] == ds.frame(5)["subtask"]
    clone = pickle.loads(pickle.dumps(ds))  # what a multiprocess loader does; image bytes are re-read from disk
    assert clone._table is None
    np.testing.assert_array_equal(clone.images("observation.images.left_wrist", idx), allimg[idx])
    np.testing.assert_array_equal(clone.column("action"), ds.column("action"))
    t, w = ds.wrench_stream(1)
    a, b = ds.episode_bounds(1)
    assert w.shape == (4 * (b - a), 2, 6) and np.all(np.diff(t) > 0)
    np.testing.assert_array_equal(w[4:8], eps[1].frames["observation.wrench"][1])
    # the last sample of frame t is taken at frame t's time; samples are 1/120 s apart
    np.testing.assert_allclose(t, (np.arange(4 * (b - a)) - 3) / 120, atol=1e-12)


def test_stats_cover_the_train_split_only(tmp_path):
    eps = _episodes(n_eps=5, ood_from=3)
    root = write_dataset(tmp_path / "ds", eps, image_mode="png")
    stats = json.loads((root / "meta/stats.json").read_text())
    train = np.concatenate([e.frames["action"] for e in eps[:3]]).astype(np.float64)
    s = stats["action"]
    np.testing.assert_allclose(s["mean"], train.mean(0), rtol=1e-6)
    np.testing.assert_allclose(s["std"], train.std(0), rtol=1e-6)
    np.testing.assert_allclose(s["q01"], np.quantile(train, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(s["q99"], np.quantile(train, 0.99, axis=0), rtol=1e-6)
    np.testing.assert_allclose(s["min"], train.min(0))
    assert s["count"] == [len(train)]
    assert np.asarray(stats["observation.wrench"]["mean"]).shape == (4, 2, 6)
    assert np.asarray(stats["observation.images.base"]["mean"]).shape == (3, 1, 1)


@pytest.mark.parametrize("codec", ["libsvtav1", "libx264"])
def test_video_roundtrip_by_timestamp(tmp_path, codec):
    eps = _episodes(n_eps=3, ood_from=3)
    root = write_dataset(tmp_path / "ds", eps, image_mode="video", video_codec=codec)
    info = json.loads((root / "meta/info.json").read_text())
    spec = info["features"]["observation.images.base"]
    assert spec["dtype"] == "video" and spec["info"]["video.codec"] == {"libsvtav1": "av1", "libx264": "h264"}[codec]
    assert (root / "videos/observation.images.base/chunk-000/file-000.mp4").exists()
    ds = LeRobotDataset(root)
    _check_numeric_roundtrip(ds, eps)
    meta = ds.episode_meta(1)
    assert meta["videos/observation.images.base/from_timestamp"] == pytest.approx(eps[0].length / 30)
    allimg = np.concatenate([ep.frames["observation.images.base"] for ep in eps]).astype(np.int32)
    idx = np.array([ds.num_frames - 1, 0, 5, 4, ds.episode_bounds(1)[0], ds.episode_bounds(2)[0] - 1])
    got = ds.images("observation.images.base", idx).astype(np.int32)
    assert got.shape == (len(idx), H, W, 3)
    for j, i in enumerate(idx):
        err = np.abs(got[j] - allimg[i]).mean()
        assert err < 6.0, (i, err)
        # it is this frame, not a neighbour: the brightness channel identifies the frame
        levels = allimg[:, :, :, 0].mean(axis=(1, 2))
        assert np.argmin(np.abs(levels - got[j, :, :, 0].mean())) in np.nonzero(levels == levels[i])[0]
    clone = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(clone.images("observation.images.base", idx), got.astype(np.uint8))
    ds.close()


def test_file_rollover_and_reading_across_files(tmp_path):
    eps = _episodes(n_eps=4, ood_from=4)
    root = write_dataset(
        tmp_path / "ds",
        eps,
        image_mode="video",
        video_codec="libx264",
        data_files_size_in_mb=1e-6,
        video_files_size_in_mb=1e-6,
    )
    assert len(list((root / "data").glob("chunk-000/file-*.parquet"))) == 4
    assert len(list((root / "videos/observation.images.base").glob("chunk-000/file-*.mp4"))) == 4
    ds = LeRobotDataset(root)
    _check_numeric_roundtrip(ds, eps)
    assert (
        ds.episode_meta(3)["data/file_index"] == 3
        and ds.episode_meta(3)["videos/observation.images.base/from_timestamp"] == 0
    )
    allimg = np.concatenate([ep.frames["observation.images.left_wrist"] for ep in eps]).astype(np.int32)
    idx = np.arange(ds.num_frames)[::3]
    got = ds.images("observation.images.left_wrist", idx).astype(np.int32)
    assert np.abs(got - allimg[idx]).mean(axis=(1, 2, 3)).max() < 6.0


def test_user_dataset_other_cameras_no_wrench_no_subtasks(tmp_path):
    eps = _episodes(
        n_eps=2, cams=("observation.images.top", "observation.images.wrist"), wrench=False, subtasks=False, ood_from=5
    )
    root = write_dataset(tmp_path / "user", eps, image_mode="video", video_codec="libx264", robot_type="so100")
    ds = LeRobotDataset(root)
    missing = [m.split(" (optional")[0] for m in ds.missing_amc_features()]
    assert all("(optional: " in m for m in ds.missing_amc_features()) and ds.missing_amc_features(optional=False) == []
    assert "observation.wrench" in missing and "subtask_index" in missing
    assert {"observation.images.base", "observation.images.left_wrist", "observation.images.right_wrist"} <= set(
        missing
    )
    fr = ds.frame(2)
    assert fr["subtask"] == fr["task"] == eps[0].task
    with pytest.raises(KeyError, match="observation.wrench"):
        ds.column("observation.wrench")
    mapped = LeRobotDataset(
        root, image_keys={"base": "observation.images.top", "right_wrist": "observation.images.wrist"}
    )
    assert mapped.camera_keys == ["base", "right_wrist"]
    assert mapped.frame(1, keys=["base"])["base"].shape == (H, W, 3)
    missing = [m.split(" (optional")[0] for m in mapped.missing_amc_features()]
    assert "observation.images.base" not in missing and "observation.images.left_wrist" in missing
    with pytest.raises(KeyError, match="not image/video features"):
        LeRobotDataset(root, image_keys=["observation.images.base"])


def test_reader_accepts_variable_length_lists_and_path_only_images(tmp_path):
    """Hugging Face `datasets` writes Sequence features as list<...> and may keep image cells as paths only."""
    import pyarrow as pa

    eps = _episodes(n_eps=2, cams=("observation.images.top",), ood_from=5)
    root = write_dataset(tmp_path / "hf", eps, image_mode="png")
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    state = pa.array(
        [list(map(float, r)) for r in table.column("observation.state").to_pylist()], pa.list_(pa.float32())
    )
    cells = table.column("observation.images.top").to_pylist()
    (root / "images").mkdir()
    for i, cell in enumerate(cells):
        (root / f"images/{i}.png").write_bytes(cell["bytes"])
    imgs = pa.array(
        [{"bytes": None, "path": f"images/{i}.png"} for i in range(len(cells))],
        pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
    )
    table = table.set_column(table.column_names.index("observation.state"), "observation.state", state)
    table = table.set_column(table.column_names.index("observation.images.top"), "observation.images.top", imgs)
    pq.write_table(table, path)
    ds = LeRobotDataset(root)
    np.testing.assert_array_equal(
        ds.column("observation.state"), np.concatenate([e.frames["observation.state"] for e in eps])
    )
    allimg = np.concatenate([e.frames["observation.images.top"] for e in eps])
    np.testing.assert_array_equal(ds.images("observation.images.top", [3, 0]), allimg[[3, 0]])


def test_broken_datasets_give_clear_errors(tmp_path):
    with pytest.raises(DatasetFormatError, match="info.json is missing"):
        LeRobotDataset(tmp_path)
    root = write_dataset(tmp_path / "ds", _episodes(n_eps=2, ood_from=5), image_mode="png")
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(DatasetFormatError, match="v2.1"):
        LeRobotDataset(root)
    info_path.write_text(json.dumps({k: v for k, v in info.items() if k != "fps"}))
    with pytest.raises(DatasetFormatError, match="'fps'"):
        LeRobotDataset(root)
    info_path.write_text(json.dumps(info))
    (root / "data/chunk-000/file-000.parquet").rename(root / "elsewhere.parquet")
    with pytest.raises(DatasetFormatError, match="data file .* is missing"):
        LeRobotDataset(root)
    (root / "elsewhere.parquet").rename(root / "data/chunk-000/file-000.parquet")
    ds = LeRobotDataset(root)
    with pytest.raises(IndexError):
        ds.frame(ds.num_frames)
    with pytest.raises(KeyError, match="image feature"):
        ds.column("observation.images.base")


def test_writer_rejects_bad_episodes(tmp_path):
    eps = _episodes(n_eps=4, ood_from=1)
    w = DatasetWriter(tmp_path / "a", image_mode="png")
    w.add_episode(eps[0])
    w.add_episode(eps[1])  # train -> ood
    with pytest.raises(ValueError, match="grouped by split"):
        w.add_episode(EpisodeData(frames=eps[2].frames, task="x", subtasks=eps[2].subtasks, split="train"))
    bad = dict(eps[2].frames)
    bad.pop("action")
    with pytest.raises(ValueError, match="missing \\['action'\\]"):
        w.add_episode(EpisodeData(frames=bad, task="x", subtasks=eps[2].subtasks, split="ood"))
    with pytest.raises(ValueError, match="reserved"):
        DatasetWriter(tmp_path / "b").add_episode(EpisodeData(frames={"index": np.zeros(3)}, task="x"))
    with pytest.raises(FileExistsError):
        DatasetWriter(tmp_path / "a")
    with pytest.raises(ValueError, match="image_mode"):
        DatasetWriter(tmp_path / "c", image_mode="jpeg")
    odd = EpisodeData(frames={"observation.images.base": np.zeros((3, 9, 10, 3), np.uint8)}, task="x")
    with pytest.raises(ValueError, match="even height and width"):
        DatasetWriter(tmp_path / "d", image_mode="video").add_episode(odd)


def test_missing_features_judged_by_the_datasets_own_state_width(tmp_path):
    """A LeRobot-written 14-D robot (state 14, action 14, no wrench, no subtasks): nothing required is missing, and
    the optional features it lacks are marked so; widths the pipeline cannot read are named with the expected shape."""
    rng = np.random.default_rng(0)

    def eps(state_w, action_w):
        s, a = rng.normal(size=(6, state_w)), rng.normal(size=(6, action_w))
        return [
            EpisodeData(frames={"observation.state": s.astype(np.float32), "action": a.astype(np.float32)}, task="t")
        ]

    ds = LeRobotDataset(write_dataset(tmp_path / "a14", eps(14, 14)))
    missing = ds.missing_amc_features()
    assert ds.missing_amc_features(optional=False) == [] and not any("expected (16,)" in m for m in missing)
    assert {m.split(" (optional: ")[0] for m in missing} == {
        "observation.images.base", "observation.images.left_wrist", "observation.images.right_wrist",
        "observation.wrench", "subtask_index",
    }  # fmt: skip
    assert all("(optional: " in m for m in missing)
    bad = LeRobotDataset(write_dataset(tmp_path / "bad", eps(14, 10)))
    assert bad.missing_amc_features(optional=False) == [
        "action (shape (10,), expected (A,) with 14 <= A <= 32: the state's columns, padded)"
    ]
