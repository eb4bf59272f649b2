"""Steering protocol: cluster/mode support filter on hand-built annotations, reversal flags, endpoints from FK,
and the whole protocol on the tiny model (same seed -> identical tables; one noise for every prompt of a state)."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from amc_jax.atoms import ATOM_INDEX as I
from amc_jax.eval import steering as st
from amc_jax.eval.policy import InferenceConfig
from amc_jax.eval.policy import InferencePolicy
from amc_jax.kinematics import Robot
from tests.eval.conftest import FAST
from tests.eval.conftest import fake_obs


def _labels(rows):
    """rows: list of (kind_right, atoms_right, kind_left, atoms_left)."""
    kind = np.array([[r[0], r[2]] for r in rows], np.int32)
    atoms = np.array([[list(r[1]), list(r[3])] for r in rows], np.int32)
    return kind, atoms


def test_supported_modes_filter():
    up, down, fwd = I["+z"], I["-z"], I["+x"]
    none = (0, (-1, -1))
    rows = []
    rows += [(1, (up, -1), *none)] * 5  # cluster 0: +z right x5 -> kept
    rows += [(1, (down, -1), *none)] * 4  # cluster 0: -z right x4 -> dropped (support 4)
    rows += [(2, (fwd, up), 2, (up, fwd))] * 3 + [(2, (up, fwd), *none)] * 2  # dual, slot order mixed: 5 right
    rows += [(3, (up, fwd), 4, (12, -1))] * 9  # drop / hold never count
    clusters = np.array([0] * 9 + [0] * 5 + [1] * 9)
    kind, atoms = _labels(rows)
    sup = st.supported_modes(clusters, kind, atoms, min_support=5)
    assert sup == {(0, 0, (up, -1)): 5, (0, 0, (fwd, up) if fwd < up else (up, fwd)): 5}
    # the left arm's 3 dual labels stay below the support
    assert st.supported_modes(clusters, kind, atoms, min_support=3)[(0, 1, tuple(sorted((up, fwd))))] == 3
    with pytest.raises(ValueError, match="labels must be"):
        st.supported_modes(clusters[:-1], kind, atoms)


def test_reversal_support_flags():
    sup = {(0, 0, (I["+z"], -1)): 5, (0, 0, (I["-z"], -1)): 6, (0, 1, (I["+x"], -1)): 7,
           (1, 0, tuple(sorted((I["+x"], I["+rz"])))): 5, (1, 0, tuple(sorted((I["-x"], I["-rz"])))): 5,
           (1, 0, tuple(sorted((I["-x"], I["+rz"])))): 5, (2, 0, (I["-z"], -1)): 5}  # fmt: skip
    states = {0: np.array([3, 8]), 1: np.array([4]), 2: np.array([9])}
    items = st.build_interventions(sup, states)
    flags = {(it.cluster, it.arm, it.atoms): it.reversal_supported for it in items}
    assert flags[(0, 0, (I["+z"], -1))] and flags[(0, 0, (I["-z"], -1))]
    assert not flags[(0, 1, (I["+x"], -1))]  # -x of the left arm unsupported
    assert flags[(1, 0, tuple(sorted((I["+x"], I["+rz"]))))]
    assert not flags[(1, 0, tuple(sorted((I["-x"], I["+rz"]))))]  # a half reversal is not the exact reversal
    assert not flags[(2, 0, (I["-z"], -1))]  # +z is supported only in another cluster
    assert len(items) == 2 * 3 + 3 + 1
    assert st.mode_prompt(0, (I["+z"], -1)) == "move the right arm up"
    assert st.mode_prompt(1, (I["+x"], I["+z"])) == "move the left arm forward and move the left arm up"


def test_cluster_and_select_deterministic():
    rng = np.random.default_rng(0)
    centers = rng.normal(size=(3, 16))
    states = np.concatenate([c + 0.01 * rng.normal(size=(10, 16)) for c in centers])
    states[:, [7, 15]] = rng.uniform(size=(30, 2)) * 100  # grippers must not matter
    cl = st.cluster_states(states, 3, seed=1)
    assert len(set(cl[:10])) == len(set(cl[10:20])) == len(set(cl[20:])) == 1 and len(set(cl)) == 3
    np.testing.assert_array_equal(cl, st.cluster_states(states, 3, seed=1))
    z = st.standardize_joints(states)
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(z.std(0), 1, atol=1e-9)
    sel = st.select_states(cl, 4, seed=2)
    assert all(len(v) == 4 and len(set(cl[v])) == 1 for v in sel.values())
    assert {k: v.tolist() for k, v in sel.items()} == {k: v.tolist() for k, v in st.select_states(cl, 4, 2).items()}
    with pytest.raises(ValueError, match="num_clusters"):
        st.cluster_states(states, 31)


@pytest.fixture(scope="module")
def robot():
    return Robot.builtin()


def test_endpoint_displacements(robot):
    rng = np.random.default_rng(3)
    s0 = rng.uniform(-0.4, 0.4, 16)
    chunk = np.repeat(s0[None], 50, 0)
    np.testing.assert_allclose(st.endpoint_displacements(robot, s0, chunk[None]), 0, atol=1e-12)
    chunk[-1, 8:15] += 0.1  # move the right arm's joints only at the endpoint
    d = st.endpoint_displacements(robot, s0, chunk[None])[0]
    np.testing.assert_allclose(d[1], 0, atol=1e-12)  # the left arm did not move
    p0, r0 = robot.fk_numpy(np.asarray(robot.qpos_from_state(jnp.asarray(s0))))
    p1, r1 = robot.fk_numpy(np.asarray(robot.qpos_from_state(jnp.asarray(chunk[-1]))))
    np.testing.assert_allclose(d[0, :3], p1[0] - p0[0], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_rotvec(d[0, 3:]).as_matrix() @ r0[0], r1[0], atol=1e-9)
    assert np.linalg.norm(d[0, :3]) > 0.01
    path = st.endpoint_displacements(robot, s0, chunk[None], path=True)
    assert path.shape == (1, 50, 2, 6)
    np.testing.assert_allclose(path[0, -1], d, atol=1e-12)


def test_endpoint_rotation_is_unwrapped_beyond_pi(robot):
    """A wrist turning +z by more than pi over the chunk stays +rz (the endpoint log alone would wrap to -rz)."""
    rng = np.random.default_rng(5)
    s0 = rng.uniform(-0.3, 0.3, 16)
    # the right arm's last joint (state dim 14) sweeps 3.6 rad; with the upper joints at rest its axis is nearly
    # vertical, so the TCP turns steadily about base z
    s0[8:15] = [0.0, 0.0, 0.0, -1.6, 0.0, 1.6, 0.0]
    chunk = np.repeat(s0[None], 50, 0)
    chunk[:, 14] = s0[14] + np.linspace(0, 3.6, 51)[1:]
    path = st.endpoint_displacements(robot, s0, chunk[None], path=True)[0, :, 0]
    p0, r0 = robot.fk_numpy(np.asarray(robot.qpos_from_state(jnp.asarray(s0))))
    p1, r1 = robot.fk_numpy(np.asarray(robot.qpos_from_state(jnp.asarray(chunk[-1]))))
    end = Rotation.from_matrix(r1[0] @ r0[0].T).as_rotvec()
    total = path[-1, 3:]
    # same rotation as the endpoint, but the accumulated vector keeps turning the same way past pi
    np.testing.assert_allclose(Rotation.from_rotvec(total).as_matrix(), r1[0] @ r0[0].T, atol=1e-9)
    assert abs(np.linalg.norm(total) - 3.6) < 0.2 and np.linalg.norm(end) < np.pi
    axis = total / np.linalg.norm(total)
    assert np.dot(end, axis) < 0  # the endpoint log alone points the other way
    assert np.all(np.diff(np.linalg.norm(path[:, 3:], axis=-1)) > 0)  # monotone: no wrap anywhere on the path


@pytest.mark.slow
def test_fk_labels_and_endpoint_criterion_agree_past_pi(robot):
    """A horizon the SPEC gate labels single (from its 10-step blocks) passes Absolute for that label, also when the
    wrist turns more than pi in 50 steps (the built-in vase task does): labels and the steering metric agree."""
    from amc_jax.eval import metrics as M
    from amc_jax.labels.gate import LabelConfig
    from amc_jax.labels.gate import label_poses

    s0 = np.zeros(16)
    s0[8:15] = [0.0, 0.0, 0.0, -1.6, 0.0, 1.6, 0.0]
    for sweep in (0.8, 3.4, -3.4):
        horizon = np.repeat(s0[None], 51, 0)  # H + 1 states: the anchor and the 50 steps after it
        horizon[:, 14] = s0[14] + np.linspace(0, sweep, 51)
        pos, rot = robot.fk_numpy(np.asarray(robot.qpos_from_state(horizon)))  # MuJoCo C: (P, arm, 3 [, 3])
        lab = label_poses(jnp.asarray(pos.swapaxes(0, 1)), jnp.asarray(rot.swapaxes(0, 1)), LabelConfig())
        assert int(lab.kind[0]) == 1, f"sweep {sweep}: gate gave kind {int(lab.kind[0])}"
        atoms = np.asarray(lab.atoms[0])
        assert atoms[0] in (10, 11)  # +rz / -rz
        disp = st.endpoint_displacements(robot, s0, horizon[None, 1:])[0]
        assert M.absolute_success(disp[0], atoms), (sweep, atoms, disp[0])
        assert not M.absolute_success(disp[0], M.reversed_mode(atoms))


@pytest.mark.slow
def test_protocol_deterministic_and_noise_fixed(tiny, robot, tmp_path):
    model, params, stats, tok = tiny
    pol = InferencePolicy(model, params, stats, tok, InferenceConfig(num_steps=2, use_force=False),
                          compiler_options=FAST)  # fmt: skip
    rng = np.random.default_rng(4)
    n = 24
    states = np.concatenate([rng.normal(0.0, 0.02, (12, 16)), rng.normal(0.4, 0.02, (12, 16))]).astype(np.float32)
    up, down, fwd, left = I["+z"], I["-z"], I["+x"], I["+y"]
    rows = ([(1, (up, -1), 1, (fwd, -1))] * 6 + [(1, (down, -1), 0, (-1, -1))] * 6
            + [(2, (fwd, left), 0, (-1, -1))] * 12)  # fmt: skip
    kind, atoms = _labels(rows)
    obs = {i: fake_obs(np.random.default_rng(100 + i), wrench=False) for i in range(n)}

    seen = []
    orig = pol.sample_fn

    def spy(p, pre, z, x0, rp, off):
        seen.append(np.asarray(x0))
        return orig(p, pre, z, x0, rp, off)

    pol.sample_fn = spy
    cfg = st.SteeringConfig(num_clusters=2, states_per_cluster=2, min_support=5, seed=3)
    calls = []
    base = st.policy_sampler(pol)

    def sampler(o, prompts, noise):
        calls.append((prompts, np.asarray(noise)))
        return base(o, prompts, noise)

    res1 = st.run_steering(sampler, lambda i: obs[i], states, kind, atoms, robot, cfg)
    pol.sample_fn = orig
    res2 = st.run_steering(st.policy_sampler(pol), lambda i: obs[i], states, kind, atoms, robot, cfg)
    assert res1["table"] == res2["table"] and res1["records"] == res2["records"]
    # one sampler call per state; every prompt row of that call got the same initial noise
    assert len(calls) == len(seen) == res1["counts"]["states"] == 4
    for x0, (prompts, noise) in zip(seen, calls):
        assert prompts[0] == "" and x0.shape[0] == st.prompt_bucket(len(prompts)) and len(prompts) == len(set(prompts))
        for row in x0:
            np.testing.assert_array_equal(row, noise)
    assert not np.array_equal(calls[0][1], calls[1][1])  # different states, different noise
    # padding the prompt batch never changes the real rows (rows are independent)
    prompts, noise = calls[0]
    a = st.policy_sampler(pol)(obs[0], prompts, noise)
    b = st.policy_sampler(pol, bucket_minimum=16)(obs[0], prompts, noise)
    assert a.shape == (len(prompts), 50, 16)
    np.testing.assert_allclose(a, b, atol=1e-5)
    c = res1["counts"]
    assert c["pairs"] == 4 and c["pairs_single"] == 3 and c["pairs_dual"] == 1
    by_type = {r["type"]: r for r in res1["table"]}
    assert by_type["Single"]["n"] == 2 * 3 and by_type["Dual"]["n"] == 2
    # +z/-z reversible, others not: 4 reversal-supported interventions are 2 independent pairs (2 states)
    assert by_type["Single"]["n_pair_ends"] == 4 and by_type["Dual"]["n_pair_ends"] == 0
    assert by_type["Single"]["n_pair"] == 2 and by_type["Dual"]["n_pair"] == 0
    md = st.write_outputs(res1, tmp_path, cfg)
    assert "| Single | 6 |" in md.read_text()
    assert (tmp_path / "steering_paths.png").stat().st_size > 1000
    assert (tmp_path / "steering.json").exists()
    # the written tables are functions of the written records alone
    from amc_jax.eval import records
    from amc_jax.eval import steering_table as ST

    head, recs = records.read_records(tmp_path, "steering")
    assert recs == res1["records"] and head["counts"] == c
    assert md.read_text() == ST.markdown_run(head, recs)
    assert all(r["slice"] == "task" and "absolute_empty" in r for r in recs)  # no frame meta: slice "task"


def test_source_arrays_and_obs_from_a_dataset():
    from tests.data.conftest import MemoryDataset

    ds = MemoryDataset([20, 15, 10], ["train", "ood", "train"], ["plug", "plug", "vase"])
    rng = np.random.default_rng(0)
    labels = {"label_kind": rng.integers(0, 5, (45, 2)).astype(np.int32),
              "label_atoms": rng.integers(-1, 12, (45, 2, 2)).astype(np.int32)}  # fmt: skip
    states, kind, atoms, frames, _ = st.source_arrays(ds, labels)
    np.testing.assert_array_equal(frames, np.r_[0:20, 35:45])  # train episodes only
    np.testing.assert_array_equal(states, ds.column("observation.state")[frames])
    np.testing.assert_array_equal(kind, labels["label_kind"][frames])
    o = st.dataset_obs(ds, 36)
    np.testing.assert_array_equal(o["state"], ds.column("observation.state")[36])
    assert sorted(o["images"]) == sorted(ds.image_keys) and o["images"]["observation.images.base"][0, 0, 0] == 36
    with pytest.raises(ValueError, match="frames"):
        st.source_arrays(ds, {k: v[:10] for k, v in labels.items()})
    with pytest.raises(ValueError, match="no frames"):
        st.source_arrays(ds, labels, split="test")


def test_mode_code_is_the_unit_code_or_the_spherical_midpoint():
    rng = np.random.default_rng(0)
    cb = rng.normal(size=(2, 13, 6)) * 3.0  # unnormalized, as the raw parameter
    unit = cb / np.linalg.norm(cb, axis=-1, keepdims=True)
    np.testing.assert_allclose(st.mode_code(cb, 1, (4, -1)), unit[1, 4])
    mid = st.mode_code(cb, 0, (0, 5))
    # the midpoint is on the sphere, equally far from both codes, and in their plane
    assert np.isclose(np.linalg.norm(mid), 1.0)
    assert np.isclose(mid @ unit[0, 0], mid @ unit[0, 5])
    resid = mid - np.linalg.lstsq(unit[0, [0, 5]].T, mid, rcond=None)[0] @ unit[0, [0, 5]]
    assert np.linalg.norm(resid) < 1e-12


def test_prompt_modes_invert_mode_prompt():
    modes = st.prompt_modes()
    for arm in (0, 1):
        for atoms in [(I["+x"], -1), (I["-rz"], -1), tuple(sorted((I["+x"], I["+z"])))]:
            assert modes[st.mode_prompt(arm, atoms)] == (arm, atoms)
    assert len(modes) == 2 * (12 + 12 * 11 // 2)  # no prompt of one arm's mode is another's


class _StubPolicy:
    """encode -> a fixed z_M per row; infer_batch records the coordinate it was given."""

    def __init__(self, z_dim=6):
        self.z_dim, self.seen = z_dim, []

    def encode(self, obs_dicts, prompts, force_windows=None):
        b = len(prompts)
        return None, np.arange(b * 2 * self.z_dim, dtype=np.float32).reshape(b, 2, self.z_dim), None

    def infer_batch(self, obs_dicts, prompts, *, noise=None, z_override=None):
        self.seen.append((list(prompts), np.asarray(z_override)))
        return np.zeros((len(prompts), 50, 16), np.float32)


def test_oracle_sampler_replaces_only_the_prompted_arms_coordinate():
    rng = np.random.default_rng(1)
    cb = rng.normal(size=(2, 13, 6))
    pol = _StubPolicy()
    prompts = ["", st.mode_prompt(0, (I["+z"], -1)), st.mode_prompt(1, (I["+x"], I["+y"]))]
    out = st.oracle_sampler(pol, cb)({}, prompts, np.zeros((50, 32)))
    assert out.shape == (3, 50, 16)
    ((seen_prompts, z),) = pol.seen
    assert seen_prompts[:3] == prompts and len(seen_prompts) == st.prompt_bucket(3)
    _, z_m, _ = pol.encode(None, seen_prompts)
    np.testing.assert_array_equal(z[0], z_m[0])  # the Empty row keeps the policy's coordinate
    np.testing.assert_allclose(z[1, 0], st.mode_code(cb, 0, (I["+z"], -1)), rtol=1e-6)
    np.testing.assert_array_equal(z[1, 1], z_m[1, 1])  # the other arm is the policy's
    np.testing.assert_allclose(z[2, 1], st.mode_code(cb, 1, (I["+x"], I["+y"])), rtol=1e-6)
    np.testing.assert_array_equal(z[2, 0], z_m[2, 0])
    np.testing.assert_array_equal(z[3:], z_m[3:])  # padding rows untouched
    with pytest.raises(ValueError, match="not a one-arm mode prompt"):
        st.oracle_sampler(pol, cb)({}, ["", "pick up the cup"], np.zeros((50, 32)))


def test_oracle_steering_on_the_tiny_model(tiny, robot, tmp_path):
    """The oracle run goes through the real InferencePolicy (z_override) and says so in its table."""
    model, params, stats, tok = tiny
    pol = InferencePolicy(model, params, stats, tok, InferenceConfig(num_steps=2, use_force=False),
                          compiler_options=FAST)  # fmt: skip
    obs = fake_obs(np.random.default_rng(7), wrench=False)
    prompts = ["", st.mode_prompt(0, (I["+z"], -1)), st.mode_prompt(0, (I["-z"], -1))]
    noise = np.asarray(np.random.default_rng(8).normal(size=(50, 32)), np.float32)
    plain = st.policy_sampler(pol)(obs, prompts, noise)
    oracle = st.oracle_sampler(pol, np.asarray(params["amc"]["codebook"]))(obs, prompts, noise)
    np.testing.assert_allclose(oracle[0], plain[0], atol=1e-5)  # Empty: the policy's own coordinate
    assert oracle.shape == plain.shape == (3, 50, 16) and np.isfinite(oracle).all()
    cfg = st.SteeringConfig(num_clusters=1, states_per_cluster=1, min_support=1, coordinate="oracle")
    kind, atoms = _labels([(1, (I["+z"], -1), 0, (-1, -1))] * 2)
    res = st.run_steering(st.oracle_sampler(pol, np.asarray(params["amc"]["codebook"])), lambda i: obs,
                          np.zeros((2, 16), np.float32), kind, atoms, robot, cfg)  # fmt: skip
    md = st.write_outputs(res, tmp_path, cfg).read_text()
    assert "Oracle coordinate" in md
    with pytest.raises(ValueError, match="steering.coordinate"):
        st.SteeringConfig(coordinate="orcale")


def test_no_atomic_labels_is_an_error_naming_what_is_missing(tmp_path):
    """Data with no atomic motion: the protocol raises (the CLI exits 1) instead of a table of 0 interventions."""
    import types

    from amc_jax.entry import run
    from tests.data.conftest import MemoryDataset

    ds = MemoryDataset([20, 15], ["train", "train"], ["plug", "plug"])
    n = ds.num_frames
    policy = types.SimpleNamespace(horizon=50, action_dim=32)  # never sampled: nothing is measurable
    none = {"label_kind": np.zeros((n, 2), np.int32), "label_atoms": np.full((n, 2, 2), -1, np.int32)}
    cfg = st.SteeringConfig(num_clusters=2, states_per_cluster=1, min_support=5)
    with pytest.raises(st.NothingMeasuredError, match=r"0 interventions.*0 single, 0 dual.*min_support"):
        st.run_on_dataset(policy, ds, tmp_path / "out", cfg, labels=none)
    assert not (tmp_path / "out" / "steering.md").exists()  # no table of zeros with p = 1
    few = {**none, "label_kind": none["label_kind"].copy(), "label_atoms": none["label_atoms"].copy()}
    few["label_kind"][:3, 0], few["label_atoms"][:3, 0, 0] = 1, 4  # 3 single labels < min_support
    with pytest.raises(st.NothingMeasuredError, match="3 single"):
        st.run_on_dataset(policy, ds, tmp_path / "out", cfg, labels=few)

    def main(argv):
        st.run_on_dataset(policy, ds, tmp_path / "out", cfg, labels=none)

    assert run(main, [], prog="eval") == 1  # a runtime failure, not a usage error and not success
