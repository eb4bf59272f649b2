"""amc_jax.conventions: the state layout against the robot spec's own slices, the label-kind codes, cameras, windows.

The independent references are the places the conventions must agree with: the kinematics spec of the built-in
robot (which joint of the MJCF sits where in the state vector), the SPEC's hand-written index lists, and the
modules that consume the constants.
"""

from __future__ import annotations

import ast
import json
import pathlib
import re

import numpy as np
import pytest

from amc_jax import conventions as C
from amc_jax.config import config_to_dict
from amc_jax.conventions import LabelKind
from amc_jax.conventions import StateLayout
from amc_jax.data import DataConfig
from amc_jax.eval.policy import CAMERA_ALIASES
from amc_jax.eval.policy import InferenceConfig
from amc_jax.kinematics.builtin import builtin_spec
from amc_jax.nn.config import get_variant
from amc_jax.nn.force import ForceConfig
from amc_jax.nn.force import fast_valid_mask
from amc_jax.sim import scene


def test_state_layout_dims():
    lay = StateLayout.from_dims(16)
    np.testing.assert_array_equal(lay.joint_dims(1), np.arange(0, 7))  # left arm first in the vector
    np.testing.assert_array_equal(lay.joint_dims(0), np.arange(8, 15))  # right arm
    assert (lay.gripper_dim(1), lay.gripper_dim(0)) == (7, 15)
    m = lay.delta_mask()
    assert m.sum() == 14 and not m[7] and not m[15]
    assert StateLayout.from_dims(14).joint_dims(0).tolist() == list(range(7, 13))  # 6-DoF arms
    with pytest.raises(ValueError, match="even"):
        StateLayout.from_dims(15)


def test_state_layout_matches_the_hand_indices_it_replaced():
    lay = StateLayout.builtin()
    assert lay.state_dim == C.STATE_DIM == 16 and lay.joints_per_arm == 7
    np.testing.assert_array_equal(lay.arm_joint_dims, np.r_[0:7, 8:15])  # steering / force-ablation JOINT_DIMS
    assert lay.arm_channels == ((8, 15), (0, 7))  # the old LossConfig.arm_channels, [right, left]
    assert lay.joint_slice("right") == slice(8, 15) and lay.joint_slice("left") == slice(0, 7)
    x = np.arange(16.0)
    assert lay.gripper(x, "right") == 15 and lay.gripper(x, "left") == 7  # planner's state16()[15] / [7]
    np.testing.assert_array_equal(lay.delta_mask(32)[16:], False)
    with pytest.raises(ValueError, match="right"):
        lay.joint_dims(2)
    with pytest.raises(ValueError, match="unknown arm"):
        lay.gripper(x, "middle")
    with pytest.raises(ValueError, match="at least 16"):
        lay.split(np.zeros(15))


def test_state_layout_agrees_with_the_builtin_robot_spec():
    spec = builtin_spec()
    lay = StateLayout.from_dims(spec.state_dim)
    for arm, (joints, grip) in spec.state_slices().items():
        assert lay.joint_slice(arm) == joints, arm
        assert grip is not None and lay.gripper_dim(arm) == grip.start, arm


def test_split_join_round_trip():
    lay = StateLayout.builtin()
    x = np.random.default_rng(0).standard_normal((3, 32))
    parts = lay.split(x)
    np.testing.assert_array_equal(parts["left"][0], x[:, 0:7])
    np.testing.assert_array_equal(parts["right"][1], x[:, 15])
    one = lay.join({arm: (q[0], g[0]) for arm, (q, g) in parts.items()})
    np.testing.assert_array_equal(one, x[0, :16])
    with pytest.raises(ValueError, match="both arms"):
        lay.join({"left": (np.zeros(7), 1.0)})
    with pytest.raises(ValueError, match="7 joints"):
        lay.join({"left": (np.zeros(6), 1.0), "right": (np.zeros(7), 1.0)})


def test_label_kind_codes():
    assert [(k.name, int(k)) for k in LabelKind] == [("NONE", 0), ("SINGLE", 1), ("DUAL", 2), ("DROP", 3), ("HOLD", 4)]
    assert C.LABEL_KIND_NAMES == ("none", "single", "dual", "drop", "hold") and C.NUM_LABEL_KINDS == 5
    # Config defaults must stay plain ints: they are dumped to JSON (an IntEnum would be written by name).
    assert C.ATOMIC_LABEL_KINDS == (1, 2, 4) and all(type(k) is int for k in C.ATOMIC_LABEL_KINDS)

    assert json.loads(json.dumps(config_to_dict(DataConfig(fake=True))))["dct_label_kinds"] == [1, 2, 4]


def test_cameras_and_slots_agree_across_rooms():
    assert C.SLOT_OF_CAMERA == {
        "base": "base_0_rgb",
        "left_wrist": "left_wrist_0_rgb",
        "right_wrist": "right_wrist_0_rgb",
    }
    assert get_variant("tiny").camera_names == C.CAMERA_SLOTS
    assert DataConfig(fake=True).camera_map == (
        ("base_0_rgb", "observation.images.base"),
        ("left_wrist_0_rgb", "observation.images.left_wrist"),
        ("right_wrist_0_rgb", "observation.images.right_wrist"),
    )
    assert scene.CAMERAS == {"base": "base_cam", "left_wrist": "left_wrist_cam", "right_wrist": "right_wrist_cam"}
    for view, slot in C.SLOT_OF_CAMERA.items():
        assert CAMERA_ALIASES[view] == CAMERA_ALIASES[f"observation.images.{view}"] == CAMERA_ALIASES[slot] == slot


def test_windows_and_offsets_are_the_ones_every_room_uses():
    assert C.SAMPLES_PER_FRAME == 4 and C.WRENCH_HZ // C.CONTROL_HZ == 4
    assert (C.SLOW_SAMPLES, C.FAST_SAMPLES, C.FUTURE_SAMPLES) == (120, 40, 200)
    assert C.RTC_OFFSETS == (0, 10, 20, 30, 40)
    f = ForceConfig()
    assert (f.slow_tokens, f.fast_tokens, f.group, f.predictor_steps) == (30, 10, 4, 200)
    assert DataConfig(fake=True).rtc_offsets == InferenceConfig().rtc_offsets == C.RTC_OFFSETS
    # Fast-window validity: the newest min(4 i, 40) samples exist at offset i.
    valid = np.asarray(fast_valid_mask(np.asarray(C.RTC_OFFSETS)))
    np.testing.assert_array_equal(valid.sum(-1), [0, 40, 40, 40, 40])
    np.testing.assert_array_equal(np.asarray(fast_valid_mask(np.array([3])))[0], np.arange(40) >= 28)


def test_fast_window_rule_is_one_function_every_consumer_calls():
    """Brute force: sample j of the end-aligned W window exists at offset i iff j >= W - min(4 i, W)."""
    import jax.numpy as jnp

    from amc_jax.data.loader import FakeSource

    for w in (40, 12):
        for i in (0, 1, 3, 9, 10, 40):
            want = np.array([j >= w - min(4 * i, w) for j in range(w)])
            np.testing.assert_array_equal(C.fast_window_valid(i, w), want)
            np.testing.assert_array_equal(np.asarray(C.fast_window_valid(jnp.asarray(i), w, xp=jnp)), want)
            np.testing.assert_array_equal(np.asarray(fast_valid_mask(np.array([i]), w))[0], want)
    assert C.fast_window_valid(np.array([[0, 10]]), 40).shape == (1, 2, 40)
    # the loader's fake rows follow the same rule
    src = FakeSource(DataConfig(fake=True))
    for k in range(4):
        row = src[k]
        np.testing.assert_array_equal(row["fast_valid"][0], C.fast_window_valid(int(row["rtc_offset"]), 40))


def test_rates_stages_and_wrench_width_are_written_once():
    """No module outside conventions.py assigns a rate or the stage tuple, or compares a channel count with 6."""

    root = pathlib.Path(__file__).resolve().parents[1]
    found = []
    for path in [*(root / "amc_jax").rglob("*.py"), *(root / "tools").glob("*.py")]:
        if path.name == "conventions.py":
            continue
        text = path.read_text()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Assign) and isinstance(node.value, (ast.Constant, ast.Tuple)):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
                value = ast.literal_eval(node.value) if _literal(node.value) else None
                if any(n in ("CONTROL_HZ", "WRENCH_HZ") for n in names) and isinstance(value, int):
                    found.append(f"{path.name}: {names} = {value}")
                if value == ("zt", "zm", "b1", "b2"):
                    found.append(f"{path.name}: {names} = the stage names")
        for m in re.finditer(r"channels > 6\b|shape\[-1\] > 6\b", text):
            found.append(f"{path.name}: {m.group()}")
    known = {"policy.py: channels > 6", "policy.py: shape[-1] > 6"}  # eval/policy.py: the runtime-layer branch
    assert [f for f in found if f not in known] == []


def _literal(node) -> bool:
    try:
        ast.literal_eval(node)
    except ValueError:
        return False
    return True
