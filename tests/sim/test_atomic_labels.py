"""End to end: atomic episodes -> LeRobot dataset -> the project's FK label gate (SPEC section 2, amc_jax.labels).

Every horizon that lies fully inside the commanded motion must carry exactly the commanded label: a single atom
(kind single), a compatible pair (kind dual, both atoms), and hold for an arm without a command. And the FK labels
of one cycle of the generator's balanced schedule (24 atomic episodes; the quickstart has three) cover every atom of
both arms, as a single and inside a dual: the label judges the data, not the commanded atom.
"""

from __future__ import annotations

import json

import pytest

from amc_jax import atoms
from amc_jax.conventions import LabelKind
from amc_jax.lerobot import LeRobotDataset
from amc_jax.sim.generate import QUICKSTART
from amc_jax.sim.generate import generate
from amc_jax.sim.generate import make_jobs

CYCLE = 24  # one cycle of the balanced atomic schedule; the quickstart's 72 atomic episodes are three


@pytest.fixture(scope="module")
def labeled(tmp_path_factory):
    """(dataset root, FK label arrays, LabelConfig) of the quickstart's atomic train episodes, without images."""
    labels_cli = pytest.importorskip("amc_jax.labels.cli")
    from amc_jax.kinematics import Robot
    from amc_jax.labels.gate import LabelConfig

    root = tmp_path_factory.mktemp("atomic") / "ds"
    jobs = make_jobs(["atomic"], {"atomic": CYCLE}, {}, seed=1, image_size=(24, 24), render=False)
    generate(root, jobs, workers=2, progress_bar=False)
    cfg = LabelConfig()
    out = labels_cli.label_dataset(labels_cli.read_states(root), Robot.builtin(), cfg, progress=False)
    return root, out, cfg


@pytest.mark.slow
def test_fk_label_gate_recovers_commanded_atoms(labeled):
    root, out, cfg = labeled
    ds = LeRobotDataset(root)
    kinds_seen = set()
    for ep in range(ds.num_episodes):
        a, _ = ds.episode_bounds(ep)
        params = json.loads(ds.episode_meta(ep)["layout"])["params"]
        for t in range(a, a + params["steps"] - cfg.horizon + 1, 5):  # horizons inside the motion
            for slot, arm in enumerate(atoms.ARMS):  # sidecar arm axis [right, left]
                cmd = params["commands"].get(arm)
                kind = int(out["label_kind"][t, slot])
                got = sorted(int(k) for k in out["label_atoms"][t, slot] if k >= 0)
                if not cmd:
                    want_kind, want = LabelKind.HOLD, [atoms.HOLD]
                else:
                    want_kind, want = (LabelKind.SINGLE if len(cmd) == 1 else LabelKind.DUAL), sorted(cmd)
                assert (kind, got) == (want_kind, want), (ep, t - a, arm, params["commands"])
                kinds_seen.add(kind)
    assert {LabelKind.SINGLE, LabelKind.HOLD} <= kinds_seen


@pytest.mark.slow
def test_fk_labels_cover_every_atom_of_both_arms(labeled):
    from amc_jax.labels.cli import counts

    root, out, _ = labeled
    assert QUICKSTART["atomic"] % CYCLE == 0  # whole cycles: what one cycle covers, the quickstart covers
    stats = counts(out)
    for arm in atoms.ARMS:
        single, dual = stats[arm]["single_atoms"], stats[arm]["dual_atoms"]
        for name in atoms.ATOM_NAMES[: atoms.HOLD]:
            assert single.get(name, 0) > 0, (arm, name, single)
            assert dual.get(name, 0) > 0, (arm, name, dual)
        # balanced: one single episode per atom and arm; its labeled frames grow with the drawn duration (55-75
        # steps: about 10-30 full horizons inside the motion), so no atom has more than 3x another's frames
        assert max(single.values()) <= 3 * min(single.values()), (arm, single)
        assert stats[arm]["kinds"]["hold"] > 0
    ds = LeRobotDataset(root)
    scenes = {json.loads(ds.episode_meta(e)["layout"])["params"]["scene"] is not None for e in range(ds.num_episodes)}
    assert scenes == {True, False}  # episodes with and without task objects
