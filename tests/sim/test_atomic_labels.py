"""End to end: atomic episodes -> LeRobot dataset -> the project's FK label gate (SPEC section 2, amc_jax.labels).

Every horizon that lies fully inside the commanded motion must carry exactly the commanded label: a single atom
(kind single), a compatible pair (kind dual, both atoms), and hold for an arm without a command.
"""

from __future__ import annotations

import json

import pytest

from amc_jax import atoms
from amc_jax.conventions import LabelKind
from amc_jax.lerobot import LeRobotDataset
from amc_jax.sim.generate import generate
from amc_jax.sim.generate import make_jobs


@pytest.mark.slow
def test_fk_label_gate_recovers_commanded_atoms(tmp_path):
    labels_cli = pytest.importorskip("amc_jax.labels.cli")
    from amc_jax.kinematics import Robot
    from amc_jax.labels.gate import LabelConfig

    jobs = make_jobs(["atomic"], {"atomic": 8}, {}, seed=1, image_size=(24, 24), render=False)
    generate(tmp_path / "ds", jobs, progress_bar=False)
    cfg = LabelConfig()
    out = labels_cli.label_dataset(labels_cli.read_states(tmp_path / "ds"), Robot.builtin(), cfg, progress=False)
    ds = LeRobotDataset(tmp_path / "ds")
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
