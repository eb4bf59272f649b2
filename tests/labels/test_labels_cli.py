"""`python -m amc_jax.labels` on tiny datasets written here: the sidecar's contents, truncation at episode ends,
meta.json, the summary, `read_states` against a direct read of the parquet rows, and clear errors for bad input."""

import hashlib
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from _labels_reference import ref_label

from amc_jax.atoms import ARMS
from amc_jax.atoms import ATOM_INDEX
from amc_jax.atoms import HOLD
from amc_jax.conventions import LabelKind
from amc_jax.kinematics import Robot
from amc_jax.kinematics import builtin_robot_xml
from amc_jax.labels import LabelConfig
from amc_jax.labels import load_sidecar
from amc_jax.labels import load_sidecar_meta
from amc_jax.labels.cli import main
from amc_jax.labels.cli import read_states
from amc_jax.labels.labeler import shared_labeler

READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
LENGTHS = (70, 40)


def _episode_states(ep: int, n: int) -> np.ndarray:
    s = np.zeros((n, 16), np.float32)
    s[:, 0:7], s[:, 8:15] = READY, READY
    s[:, 7] = s[:, 15] = 1.0
    t = np.arange(n) / 30.0
    if ep == 0:
        s[:, 8 + 6] += 0.3 * t  # right joint 7: -rz
    else:
        s[:, 6] -= 0.3 * t  # left joint 7 the other way: +rz
    return s


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from amc_jax.lerobot import EpisodeData
    from amc_jax.lerobot import write_dataset

    root = tmp_path_factory.mktemp("ds") / "tiny"
    eps = [
        EpisodeData(
            frames={"observation.state": _episode_states(e, n), "action": np.zeros((n, 32), np.float32)},
            task=f"task {e}",
        )
        for e, n in enumerate(LENGTHS)
    ]
    write_dataset(root, eps, fps=30)
    return root


@pytest.fixture(scope="module")
def labeled(dataset):
    rc = main(["--dataset", str(dataset), "--robot", "builtin", "--batch", "16", "--no-progress"])
    assert rc == 0
    return dataset / "amc_labels"


def test_sidecar_contents(labeled, capsys):
    z = load_sidecar(labeled)
    n = sum(LENGTHS)
    assert z["label_kind"].shape == (n, 2) and z["label_weights"].shape == (n, 2, 13)
    np.testing.assert_array_equal(z["index"], np.arange(n))
    np.testing.assert_array_equal(z["episode_index"], np.repeat([0, 1], LENGTHS))
    np.testing.assert_array_equal(z["frame_index"], np.concatenate([np.arange(k) for k in LENGTHS]))
    # horizon truncation: valid steps min(50, T - 1 - t)
    expect_h = np.concatenate([np.minimum(50, k - 1 - np.arange(k)) for k in LENGTHS])
    np.testing.assert_array_equal(z["label_horizon"][:, 0], expect_h)
    np.testing.assert_array_equal(z["label_horizon"][:, 1], expect_h)
    # episode 0: right arm spins -rz with a full horizon, left holds
    full0 = np.arange(0, LENGTHS[0] - 50)
    assert np.all(z["label_kind"][full0, 0] == LabelKind.SINGLE)
    assert np.all(z["label_atoms"][full0, 0, 0] == ATOM_INDEX["-rz"])
    assert np.all(z["label_kind"][: LENGTHS[0], 1] == LabelKind.HOLD)
    assert np.all(z["label_atoms"][: LENGTHS[0], 1, 0] == HOLD)
    # episode 1 (40 frames < H): right holds, left turns +rz while enough of the horizon moves
    e1 = slice(LENGTHS[0], None)
    assert np.all(z["label_kind"][e1, 0] == LabelKind.HOLD)
    assert (
        z["label_kind"][LENGTHS[0], 1] == LabelKind.SINGLE and z["label_atoms"][LENGTHS[0], 1, 0] == ATOM_INDEX["+rz"]
    )
    # the last frame of an episode sees no motion at all: hold
    assert z["label_kind"][n - 1, 1] == LabelKind.HOLD and z["label_kind"][LENGTHS[0] - 1, 0] == LabelKind.HOLD
    # displacement over the valid part: 0.3 rad/s for valid/30 s
    np.testing.assert_allclose(z["displacement"][0, 0, 5], -0.5, atol=2e-4)
    np.testing.assert_allclose(z["displacement"][LENGTHS[0], 1, 5], 0.3 * 39 / 30, atol=2e-4)
    # the same as calling the labeler directly on the padded horizons
    st = _episode_states(1, LENGTHS[1])
    idx = np.minimum(np.arange(LENGTHS[1])[:, None] + np.arange(51)[None], LENGTHS[1] - 1)
    direct = shared_labeler(Robot.builtin(), LabelConfig())(st[idx][-16:])  # the CLI's 16-row bucket
    np.testing.assert_array_equal(np.asarray(direct.kind), z["label_kind"][-16:])
    np.testing.assert_allclose(np.asarray(direct.weights), z["label_weights"][-16:], atol=1e-6)


def test_label_dataset_equals_the_host_horizons_path(dataset):
    """The device-side horizon gather gives the labels of `_horizons` + `labeler(x)` on the host, bit for bit, for a
    batch size that leaves a padded last batch and batches that cross the episode boundary."""
    from amc_jax.labels import cli

    data = read_states(dataset)
    robot, cfg, batch = Robot.builtin(), LabelConfig(), 32
    got = cli.label_dataset(data, robot, cfg, batch=batch, progress=False)
    lab = shared_labeler(robot, cfg)
    n = len(data.states)
    for i0 in range(0, n, batch):
        rows = np.arange(i0, min(i0 + batch, n))
        x, valid = cli._horizons(data, rows, cfg.horizon)
        x = np.concatenate([x, np.broadcast_to(x[:1], (batch - len(rows),) + x.shape[1:])])
        ref = lab(x)
        m = len(rows)
        for k, slot in enumerate(ARMS.index(a) for a in robot.arm_names):
            np.testing.assert_array_equal(got["label_kind"][rows, slot], np.asarray(ref.kind[:m, k]))
            np.testing.assert_array_equal(got["label_atoms"][rows, slot], np.asarray(ref.atoms[:m, k]))
            np.testing.assert_array_equal(got["label_weights"][rows, slot], np.asarray(ref.weights[:m, k]))
            np.testing.assert_array_equal(got["displacement"][rows, slot], np.asarray(ref.displacement[:m, k]))
            np.testing.assert_array_equal(got["label_probs"][rows, slot], np.asarray(ref.probs[:m, k]))
            np.testing.assert_array_equal(got["label_active_blocks"][rows, slot], np.asarray(ref.n_active[:m, k]))
            np.testing.assert_array_equal(got["label_horizon"][rows, slot], valid)


def test_sidecar_npz_reads_back_exactly(tmp_path):
    """labels.npz (deflate level 1, displacement stored) is a plain npz: np.load gives the arrays written."""
    from amc_jax.labels.sidecar import empty_fields
    from amc_jax.labels.sidecar import write_sidecar

    rng = np.random.default_rng(0)
    arrays = empty_fields(257)
    for a in arrays.values():
        a[...] = rng.integers(-1, 13, a.shape) if a.dtype.kind == "i" else rng.standard_normal(a.shape)
    arrays.update(index=np.arange(257), episode_index=np.zeros(257, np.int64), frame_index=np.arange(257))
    expect = {k: v.copy() for k, v in arrays.items()}
    write_sidecar(tmp_path / "amc_labels", arrays, {})
    with np.load(tmp_path / "amc_labels" / "labels.npz") as z:
        assert sorted(z.files) == sorted(expect)
        for k, v in expect.items():
            assert z[k].dtype == v.dtype
            np.testing.assert_array_equal(z[k], v)
    assert sorted(load_sidecar(tmp_path)) == sorted(expect)


def test_meta_and_summary(dataset, labeled, capsys):
    meta = load_sidecar_meta(labeled)
    assert meta["version"] == 1 and meta["num_frames"] == sum(LENGTHS) and meta["arms"] == ["right", "left"]
    assert meta["robot"]["model_sha256"] == hashlib.sha256(builtin_robot_xml().read_bytes()).hexdigest()
    assert meta["config"] == LabelConfig().to_dict()
    assert meta["counts"]["right"]["single_atoms"]["-rz"] >= LENGTHS[0] - 50
    json.dumps(meta)
    rc = main(
        [
            "--dataset",
            str(dataset),
            "--robot",
            "builtin",
            "--batch",
            "16",
            "--no-progress",
            "--out",
            str(dataset / "other"),
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "| right |" in out and "| left (single/dual) |" in out and "single" in out
    np.testing.assert_array_equal(load_sidecar(dataset / "other")["label_kind"], load_sidecar(labeled)["label_kind"])


def test_data_pipeline_reader_accepts_the_sidecar(dataset, labeled):
    from amc_jax.data.labels import load_labels

    src = load_labels(dataset, sum(LENGTHS))
    row = src.get(3)
    assert row["label_kind"][0] == LabelKind.SINGLE and row["label_horizon"][0] == 50


def _read_parquet_direct(root, state_key):
    """Reference: (states, episode_index, frame_index) of every data/**/*.parquet row, ordered by (episode, frame),
    read with pyarrow alone (no meta/episodes, no amc_jax reader)."""
    files = sorted((root / "data").glob("**/*.parquet"))
    assert files, f"{root}: no data/**/*.parquet files"
    table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
    ep = np.asarray(table.column("episode_index").to_numpy(zero_copy_only=False)).reshape(-1)
    fr = np.asarray(table.column("frame_index").to_numpy(zero_copy_only=False)).reshape(-1)
    order = np.lexsort((fr, ep))
    states = np.asarray(table.column(state_key).to_pylist(), dtype=np.float32)[order]
    return states, ep[order], fr[order]


def test_read_states_matches_a_direct_parquet_read(tmp_path, dataset):
    # a hand-written data file in the LeRobot layout (rows shuffled), read without amc_jax.lerobot
    root = tmp_path / "raw"
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta").mkdir()
    rows = []
    for e, n in enumerate(LENGTHS):
        s = _episode_states(e, n)
        rows += [(s[t].tolist(), e, t) for t in range(n)]
    perm = np.random.default_rng(0).permutation(len(rows))
    rows = [rows[i] for i in perm]
    table = pa.table(
        {
            "observation.state": pa.array([r[0] for r in rows], pa.list_(pa.float32(), 16)),
            "episode_index": pa.array([r[1] for r in rows], pa.int64()),
            "frame_index": pa.array([r[2] for r in rows], pa.int64()),
        }
    )
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")
    states, ep, fr = _read_parquet_direct(root, "observation.state")
    ref = read_states(dataset)
    np.testing.assert_array_equal(states, ref.states)
    np.testing.assert_array_equal(ep, ref.episode_index)
    np.testing.assert_array_equal(fr, ref.frame_index)


def test_clear_errors(tmp_path, dataset, capsys):
    assert main(["--dataset", str(tmp_path / "nope"), "--robot", "builtin", "--no-progress"]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["--dataset", str(tmp_path / "empty"), "--robot", "builtin", "--no-progress"]) == 2
    assert "meta/info.json is missing" in capsys.readouterr().err
    assert main(["--dataset", str(dataset), "--state-key", "observation.joints", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no feature 'observation.joints'" in err and "observation.state" in err
    # the built-in arms without grippers: state [q_L, q_R] = 14 against 16-D states
    arms = [{"name": a, "joints": [f"{a}_joint{i}" for i in range(1, 8)], "tcp_body": f"{a}_link7"} for a in ARMS]
    (tmp_path / "nogrip.json").write_text(json.dumps({"arms": arms, "model": str(builtin_robot_xml())}))
    assert main(["--dataset", str(dataset), "--robot", str(tmp_path / "nogrip.json"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "state dim 16 of the dataset does not match the robot spec: 14" in err
    # a spec that does not fit the model: the message names the model's chain
    arms[0]["joints"] = arms[0]["joints"][:6]
    (tmp_path / "six.json").write_text(json.dumps({"arms": arms, "model": str(builtin_robot_xml())}))
    assert main(["--dataset", str(dataset), "--robot", str(tmp_path / "six.json"), "--no-progress"]) == 2
    assert "missing from the spec: ['right_joint7']" in capsys.readouterr().err
    assert main(["--dataset", str(dataset), "--set", "n_blocks=7", "--no-progress"]) == 2
    assert "multiple of n_blocks" in capsys.readouterr().err


THREE_DOF_XML = """
<mujoco model="three">
  <worldbody>
    <body name="base" pos="0.1 0.2 0.3" euler="0 0 0.5">
      <geom type="box" size="0.05 0.05 0.05"/>
      <body name="l1" pos="0 0 0.1">
        <joint name="a1" axis="0 0 1" range="-170 170"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.2" size="0.03"/>
        <body name="l2" pos="0 0 0.2">
          <joint name="a2" axis="0 1 0" range="-170 170"/>
          <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03"/>
          <body name="l3" pos="0.3 0 0">
            <joint name="a3" axis="0 1 0" range="-170 170"/>
            <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.03"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_single_arm_robot_fills_its_slot_only(tmp_path):
    from amc_jax.lerobot import EpisodeData
    from amc_jax.lerobot import write_dataset

    (tmp_path / "three.xml").write_text(THREE_DOF_XML)
    spec = {
        "arms": [{"name": "left", "joints": ["a1", "a2", "a3"], "tcp_body": "l3", "tcp_offset": [0.2, 0, 0]}],
        "model": "three.xml",
    }
    (tmp_path / "three.json").write_text(json.dumps(spec))
    n = 30
    s = np.zeros((n, 3), np.float32)
    s[:, 0] = 0.4 * np.arange(n) / 30.0  # yaw about the base z: the TCP turns +rz and sweeps sideways
    root = tmp_path / "ds3"
    write_dataset(root, [EpisodeData(frames={"observation.state": s}, task="yaw")], fps=30)
    assert (
        main(["--dataset", str(root), "--robot", str(tmp_path / "three.json"), "--batch", "16", "--no-progress"]) == 0
    )
    z = load_sidecar(root)
    assert np.all(z["label_kind"][:, 0] == 0) and np.all(z["label_horizon"][:, 0] == 0)
    assert np.all(z["label_atoms"][:, 0] == -1) and np.all(z["label_weights"][:, 0] == 0)
    np.testing.assert_array_equal(z["label_horizon"][:, 1], np.minimum(50, n - 1 - np.arange(n)))
    # reference: MuJoCo C FK of the padded horizons + the float64 numpy gate
    robot = Robot.from_spec_arg(str(tmp_path / "three.json"))
    idx = np.minimum(np.arange(n)[:, None] + np.arange(51)[None], n - 1)
    pos, rot = robot.fk_numpy(np.asarray(robot.qpos_from_state(s[idx]), np.float64))
    for t in range(n):
        ref = ref_label(pos[t, :, 0], rot[t, :, 0], LabelConfig())
        np.testing.assert_allclose(z["displacement"][t, 1], ref["displacement"], atol=5e-5)
        if min(ref["margin_p"], ref["margin_s"]) > 1e-3:
            assert z["label_kind"][t, 1] == ref["kind"]
    assert z["displacement"][0, 1, 5] == pytest.approx(0.4 * 29 / 30, abs=1e-4)  # yaw about base z
    assert load_sidecar_meta(root)["counts"].keys() == {"left"}


def test_no_single_label_warns(tmp_path, capsys):
    """A dataset whose arms never move on their own gets 0 single labels: the CLI says so (and still writes)."""
    from amc_jax.labels.cli import no_atomic_motion_warnings
    from amc_jax.lerobot import EpisodeData
    from amc_jax.lerobot import write_dataset

    s = _episode_states(0, 60)
    s[:, 8 + 6] = READY[6]  # no motion at all: every horizon holds
    root = tmp_path / "still"
    write_dataset(root, [EpisodeData(frames={"observation.state": s, "action": np.zeros((60, 32), np.float32)},
                                     task="stand still")], fps=30)  # fmt: skip
    assert main(["--dataset", str(root), "--batch", "16", "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "warning: none of the 60 frames has a single-atom label" in err
    assert (root / "amc_labels").is_dir()
    kinds = {"none": 10, "single": 0, "dual": 0, "drop": 0, "hold": 0}
    (line,) = no_atomic_motion_warnings({"right": {"kinds": kinds}}, 10)
    assert "has an atomic label" in line and "z_T has no rows" in line
    kinds["single"] = 1
    assert no_atomic_motion_warnings({"right": {"kinds": kinds}}, 10) == []


def test_states_outside_your_robots_limits_are_reported(tmp_path, capsys):
    """Your own robot (spec + model): a joint past its range or a gripper below 0 is an error naming the frame, in
    the labels CLI, the norm stats and the data source (3.0 rad on a joint limited to 1.26, a gripper at -0.9)."""
    import shutil

    from amc_jax.data import compute_norm_stats
    from amc_jax.data import make_source
    from amc_jax.data import robot_layout
    from amc_jax.data import validate
    from amc_jax.data.loader import DataConfig
    from amc_jax.kinematics import RobotSpec
    from amc_jax.lerobot import EpisodeData
    from amc_jax.lerobot import LeRobotDataset
    from amc_jax.lerobot import write_dataset
    from amc_jax.lerobot.fingerprint import FINGERPRINT_KEY
    from tests.kinematics.third_party import spec_path
    from tests.kinematics.third_party import write_model

    spec, model = spec_path("aloha"), write_model(tmp_path, "aloha")
    layout = RobotSpec.from_file(spec).layout()
    s = np.zeros((40, layout.state_dim), np.float32)
    for arm in layout.arms:
        s[:, layout.gripper_dim(arm)] = 0.5
    root = tmp_path / "ds"
    write_dataset(root, [EpisodeData(frames={"observation.state": s, "action": s.copy()}, task="t")], fps=30)
    assert main(["--dataset", str(root), "--robot", str(spec), "--model", str(model), "--no-progress"]) == 0
    side = root / "amc_labels"

    shoulder = layout.joint_dims(layout.arms[0])[1]
    for col, value, what in ((shoulder, 3.0, "shoulder"), (layout.gripper_dim(layout.arms[1]), -0.9, "gripper")):
        bad_root = tmp_path / f"bad_{what}"
        b = s.copy()
        b[25:, col] = value
        write_dataset(bad_root, [EpisodeData(frames={"observation.state": b, "action": b.copy()}, task="t")], fps=30)
        capsys.readouterr()
        assert main(["--dataset", str(bad_root), "--robot", str(spec), "--model", str(model), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "episode 0, frame 25" in err and f"column {col}" in err and what in err and "outside the robot" in err
        shutil.copytree(side, bad_root / "amc_labels")  # the sidecar of the good data names the robot and model
        meta_file = bad_root / "amc_labels" / "meta.json"  # as a sidecar written before fingerprints: accepted
        meta = json.loads(meta_file.read_text())
        meta.get("dataset", {}).pop(FINGERPRINT_KEY, None)
        meta_file.write_text(json.dumps(meta))
        ds = LeRobotDataset(bad_root)
        limits = validate.limits_of_robot(robot_layout.resolve_robot(None, bad_root / "amc_labels"))
        assert limits is not None and what in limits.names[col]
        with pytest.raises(validate.DataError, match=f"episode 0, frame 25.*{what}"):
            compute_norm_stats(ds, layout=layout, limits=limits, action_horizon=8)
        cfg = DataConfig(dataset=str(bad_root), vision=False, labels="auto", wrench_key=None, wrench_channels=20)
        with pytest.raises(validate.DataError, match=f"episode 0, frame 25.*{what}"):
            make_source(cfg, dataset=ds)
