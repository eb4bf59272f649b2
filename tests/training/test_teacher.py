"""The z_M teacher is the frozen z_T direction on the row's atomic prompt (issue 16, item 2; `training.teacher`).

The slow test trains z_T for a few updates on a labelled dataset, then z_M from it, and checks the sidecar against an
independent recomputation: the z_T checkpoint's vision-free coordinates on batches whose prompt is built from the FK
label (a separate pipeline, indexed by frame), validity from the label file itself, and the same table (bit for bit)
after the z_M run resumed to its last step. The z_M parameters' own vision-free direction on the same rows differs:
the teacher does not follow the student.
"""

from __future__ import annotations

import numpy as np
import pytest

from amc_jax.training import teacher as teacher_lib

from .test_codebook_learning import _dataset


def test_table_roundtrip_and_attach(tmp_path):
    rs = np.random.default_rng(0)
    t = teacher_lib.TeacherTable(rs.standard_normal((5, 2, 3)), rs.random((5, 2)) < 0.5, {"init_from": "x"})
    t.save(tmp_path / "t.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["t.npz"]  # no temporary file left behind
    u = teacher_lib.TeacherTable.load(tmp_path / "t.npz")
    np.testing.assert_array_equal(u.d, t.d)
    np.testing.assert_array_equal(u.valid, t.valid)
    assert u.meta == {"init_from": "x"}
    out = teacher_lib.attach(u)({"frame_index": np.array([4, 0]), "x": np.zeros(2)})
    np.testing.assert_array_equal(out["teacher_d"], t.d[[4, 0]])
    np.testing.assert_array_equal(out["teacher_valid"], t.valid[[4, 0]])
    with pytest.raises(ValueError, match="outside the teacher table's 5 frames"):
        teacher_lib.attach(u)({"frame_index": np.array([5])})
    with pytest.raises(ValueError, match=r"\(N, arms, Z\)"):
        teacher_lib.TeacherTable(np.zeros((5, 2)), np.zeros((5, 2), bool))


def test_table_is_one_compiled_batch_shape_padded_at_the_end(monkeypatch):
    """Batches of `batch_size` rows (the last one short, padded): one trace of the direction function for the whole
    table, and each row's direction equals that row computed alone (padding and dispatch-ahead change nothing)."""
    import jax

    from . import helpers as h

    batches = []
    for i, n in enumerate((4, 4, 3)):  # 11 rows, the last batch short
        b = h.make_batch(i, n)
        b["frame_index"] = np.arange(4 * i, 4 * i + n, dtype=np.int32)
        batches.append(b)
    monkeypatch.setattr(teacher_lib, "make_dataset", lambda *a, **k: iter(batches))
    policy, params = h.make_policy(), h.init_params(jax.random.key(0))
    traces = []

    class Counting:  # the Policy view, counting how often the jitted function traces encode
        def encode(self, *a, **k):
            traces.append(1)
            return policy.encode(*a, **k)

        def __getattr__(self, name):
            return getattr(policy, name)

    table = teacher_lib.compute_teacher(Counting(), params, teacher_lib.DataConfig(dataset="unused"), num_frames=11,
                                        atomic_kinds=(1, 2, 4), batch_size=4)  # fmt: skip
    assert len(traces) == 1 and table.meta["rows"] == 11
    for b in batches:
        for i in range(len(b["frame_index"])):
            row = jax.tree.map(lambda x, i=i: x[i : i + 1], b)
            d = np.asarray(policy.coordinates(params, policy.encode(params, row, vision=False)).d)[0]
            np.testing.assert_allclose(table.d[b["frame_index"][i]], d, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(table.valid[b["frame_index"]], np.isin(b["label_kind"], (1, 2, 4)))


@pytest.mark.long  # about 140 s, three training runs compiled: CI's second stage
def test_zm_teacher_is_frozen_zt_on_atomic_prompts(tmp_path):
    import jax

    from amc_jax.config import load_config
    from amc_jax.data import make_dataset
    from amc_jax.nn.routes import build_model
    from amc_jax.train import build_policy
    from amc_jax.train import train
    from amc_jax.training.checkpoints import load_params

    root = tmp_path / "ds"
    _dataset(root)
    common = ["progress=false", "tensorboard=false", "async_save=false", "cf_from_frac=null",
              "stabilize_from_frac=null", "log_interval=1"]  # fmt: skip
    zt = load_config(f"configs/zt.py:tiny,dataset={root},steps=4", [*common, "save_interval=4"])
    train(zt, tmp_path / "zt")
    # the dataset has no cameras: z_M's full observation declares every slot absent (zero images, mask False)
    no_cams = "data.camera_map={'base_0_rgb': None, 'left_wrist_0_rgb': None, 'right_wrist_0_rgb': None}"
    zm_over = [*common, "save_interval=2", f"init_from={tmp_path / 'zt'}", "peak_lr=3e-3", no_cams]
    zm = load_config(f"configs/zm.py:tiny,dataset={root},steps=2", zm_over)
    train(zm, tmp_path / "zm")
    path = tmp_path / "zm" / teacher_lib.FILENAME
    first = path.read_bytes()
    table = teacher_lib.TeacherTable.load(path)
    assert table.meta["init_from"] == str(tmp_path / "zt") and table.meta["prompt_source"] == "label"

    # validity is the label file's atomic kinds (single, dual, hold), per frame and arm
    kind = np.load(root / "amc_labels" / "labels.npz")["label_kind"]
    np.testing.assert_array_equal(table.valid, np.isin(kind, (1, 2, 4)))
    assert table.valid.all()  # every row of this dataset carries a single or hold label on both arms

    # an independent recomputation from the z_T checkpoint: label prompts, no images, by frame index
    model, _, _ = build_model(zt)
    policy = build_policy(zt, model)
    zt_params, _ = load_params(tmp_path / "zt")
    zm_params, _ = load_params(tmp_path / "zm")
    tcfg = zm.data.replace(prompt_source="label", vision=False, augment=False)
    batch = next(iter(make_dataset(tcfg, split="train", train=False, global_batch=16, seed=3)))

    @jax.jit
    def vision_free_d(params, batch):
        return policy.coordinates(params, policy.encode(params, batch, vision=False)).d

    def direction(params):
        return np.asarray(vision_free_d(params, batch))

    frames = batch["frame_index"]
    np.testing.assert_allclose(table.d[frames], direction(zt_params), atol=2e-6)
    assert np.abs(direction(zm_params) - table.d[frames]).max() > 1e-4  # the student moved; the teacher did not

    # resume to the last step: the run reads its own table back, unchanged
    zm2 = load_config(f"configs/zm.py:tiny,dataset={root},steps=4", zm_over)
    train(zm2, tmp_path / "zm", allow_config_change=True)
    assert path.read_bytes() == first
