"""Robot description for FK, labels and the state layout: arms, their joints, TCPs, base frames and state columns.

`RobotSpec` is a frozen dataclass of names only (no model), so configs and CLIs can carry it; `Robot`
(`amc_jax.kinematics.robot`) checks it against an MJCF/URDF and builds the FK. `RobotSpec.layout()` is the
`amc_jax.conventions.StateLayout` every consumer of the dataset's state / action vectors reads.

One or two arms. Each arm has a `name` (any string, e.g. "panda" or "left_viperx") and a `role`, "right" or "left":
the model's arm slot, i.e. which codebook and which half of every [right, left] pair it uses (default: the name, when
the name is "right" / "left"). A single-arm robot fills one slot; the other slot is absent and masked out.

Frames: each arm's TCP pose is expressed in ITS base body's frame (`ArmSpec.base_body`, default the robot's
`base_body`), so "+x" means forward for that arm even when two arms face each other (ALOHA). The TCP is
`tcp_offset` (m) in `tcp_body`'s frame; `tool_axis` names the tcp_body axis pointing out of the tool. The 0.20 m
along +z default applies only where the tool axis is +z (the built-in robot); any other tool axis needs an explicit
`tcp_offset`, and a JSON spec that leaves `tcp_offset` out gets a warning.

State columns (`state_columns`): one entry per column of the dataset's state vector, each a joint name of an arm,
"<arm name>.gripper" (that arm's gripper value g in [0, 1], 1 = open) or null (a column the robot model does not
use). Left out, the SPEC layout [q_L, g_L, q_R, g_R] (left arm first; a single arm [q, g]) is assumed.
`action_columns` (optional) does the same for the action vector when its columns are ordered differently; the
loader reorders actions into the state's column order, and every consumer works in that order.

Arm axes are stored and returned in the order [right, left] (by role).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import runpy
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from amc_jax.atoms import ARMS
from amc_jax.conventions import STATE_ARM_ORDER
from amc_jax.conventions import StateLayout

__all__ = ["ArmSpec", "RobotSpec", "SpecError", "TOOL_AXES", "GRIPPER_COLUMN"]

log = logging.getLogger(__name__)

DEFAULT_TCP_DISTANCE = 0.20  # SPEC section 1: 0.20 m along the last wrist link's local z (the built-in robot)
DEFAULT_TCP_OFFSET = (0.0, 0.0, DEFAULT_TCP_DISTANCE)
TOOL_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
GRIPPER_COLUMN = "{arm}.gripper"  # state column name of an arm's gripper value


class SpecError(ValueError):
    """A robot spec that does not match its model file, or is malformed."""


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    """One arm.

    name: any name ("right" / "left" also set the role); used in errors and in the gripper column name.
    joints: the arm's hinge/slide joints, proximal to distal (any count).
    tcp_body: the body whose frame carries the TCP (the last wrist link or a flange / TCP link).
    tcp_offset: TCP position in `tcp_body`'s frame (m). None: 0.20 m along +z, allowed only for tool_axis "+z".
    tool_axis: the tcp_body axis pointing out of the tool ("+x", "-x", ..., "+z"); when given, tcp_offset must not
        point against or across it (None: unstated, no check).
    role: "right" or "left": the model's arm slot (default: the name, if it is one of them).
    base_body: the body whose frame this arm's TCP pose is expressed in (None: the robot's base_body).
    gripper_joints: finger joints set together from the gripper value g (empty: no finger joints in the model).
    gripper: whether the state vector carries a gripper value g for this arm (None: iff gripper_joints).
    gripper_range: joint positions (closed, open) for g = 0 and g = 1, one pair for every finger joint or one pair
        per finger joint (a mirrored finger has its own); None takes each finger joint's own range.
    gripper_actuator: the actuator commanding the gripper, if any (used by simulation, not by FK).
    """

    # Sequences are accepted (a JSON spec gives lists) and stored as tuples by __post_init__, which checks lengths.
    name: str
    joints: Sequence[str]
    tcp_body: str
    tcp_offset: Sequence[float] | None = None
    gripper_joints: Sequence[str] = ()
    gripper_range: Sequence | None = None
    gripper_actuator: str | None = None
    role: str | None = None
    base_body: str | None = None
    tool_axis: str | None = None
    gripper: bool | None = None

    def __post_init__(self):
        role = self.role if self.role is not None else (self.name if self.name in ARMS else None)
        if role not in ARMS:
            raise SpecError(
                f"arm {self.name!r}: role must be one of {ARMS} (name the arm 'right' / 'left' or give role), "
                f"got {self.role!r}"
            )
        object.__setattr__(self, "role", role)
        object.__setattr__(self, "joints", tuple(self.joints))
        object.__setattr__(self, "gripper_joints", tuple(self.gripper_joints))
        if not self.joints:
            raise SpecError(f"arm {self.name!r} has no joints")
        if len(set(self.joints)) != len(self.joints):
            raise SpecError(f"arm {self.name!r} lists a joint twice: {self.joints}")
        if self.tool_axis is not None and self.tool_axis not in TOOL_AXES:
            raise SpecError(f"arm {self.name!r}: tool_axis must be one of {sorted(TOOL_AXES)}, got {self.tool_axis!r}")
        if self.tcp_offset is None:
            if self.tool_axis not in (None, "+z"):
                raise SpecError(
                    f"arm {self.name!r}: tcp_offset is missing, and the default (0.20 m along +z) does not apply to "
                    f"tool_axis {self.tool_axis!r}: give tcp_offset (m, in {self.tcp_body!r}'s frame)"
                )
            object.__setattr__(self, "tcp_offset", DEFAULT_TCP_OFFSET)
        off = tuple(float(x) for x in self.tcp_offset)
        object.__setattr__(self, "tcp_offset", off)
        if len(off) != 3 or not np.all(np.isfinite(off)):
            raise SpecError(f"arm {self.name!r}: tcp_offset must have 3 finite entries (m), got {off}")
        norm = float(np.linalg.norm(off))
        if self.tool_axis is not None and norm > 0 and float(np.dot(off, TOOL_AXES[self.tool_axis])) < 0.5 * norm:
            raise SpecError(
                f"arm {self.name!r}: tcp_offset {off} points against or across tool_axis {self.tool_axis!r} "
                "(more than 60 degrees off it): fix the offset or the axis"
            )
        gripper = bool(self.gripper_joints) if self.gripper is None else bool(self.gripper)
        if self.gripper_joints and not gripper:
            raise SpecError(f"arm {self.name!r}: gripper=false, but gripper_joints {self.gripper_joints} are given")
        object.__setattr__(self, "gripper", gripper)
        if self.gripper_range is not None:
            gr = self.gripper_range
            pairs = [gr] if len(gr) == 2 and all(np.isscalar(x) for x in gr) else list(gr)
            try:
                pairs = tuple(tuple(float(x) for x in p) for p in pairs)
            except TypeError as e:
                raise SpecError(
                    f"arm {self.name!r}: gripper_range must be (closed, open) or one pair per finger joint, got {gr}"
                ) from e
            if len(pairs) not in (1, len(self.gripper_joints)) or any(len(p) != 2 or p[0] == p[1] for p in pairs):
                raise SpecError(
                    f"arm {self.name!r}: gripper_range must be one distinct (closed, open) pair, or one per finger "
                    f"joint ({len(self.gripper_joints)}), got {gr}"
                )
            object.__setattr__(self, "gripper_range", pairs[0] if len(pairs) == 1 else pairs)

    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def has_gripper(self) -> bool:
        """The state vector carries a gripper value for this arm."""
        return bool(self.gripper)

    @property
    def state_dim(self) -> int:
        return self.dof + int(self.has_gripper)

    @property
    def gripper_column(self) -> str:
        return GRIPPER_COLUMN.format(arm=self.name)

    def gripper_ranges(self) -> tuple[tuple[float, float], ...] | None:
        """One (closed, open) pair per finger joint, or None (take each joint's own range from the model)."""
        if self.gripper_range is None:
            return None
        gr = self.gripper_range
        if len(gr) == 2 and all(np.isscalar(x) for x in gr):
            return tuple(tuple(gr) for _ in self.gripper_joints)  # type: ignore[misc]
        return tuple(gr)  # type: ignore[arg-type]


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """One or two arms plus the base body; arms are kept in [right, left] role order whatever order they come in.

    expected_dof: optional per-arm DoF check (e.g. 7), so a spec written for a 7-DoF arm fails loudly on a
    model whose chain is shorter. state_columns / action_columns: see the module docstring.
    """

    arms: Sequence[ArmSpec]  # stored as a tuple in [right, left] order
    base_body: str = "base"
    expected_dof: int | None = None
    state_columns: Sequence[str | None] | None = None
    action_columns: Sequence[str | None] | None = None

    def __post_init__(self):
        arms = tuple(self.arms)
        if not 1 <= len(arms) <= 2:
            raise SpecError(f"a robot has one or two arms, got {len(arms)}")
        names = [a.name for a in arms]
        if len(set(names)) != len(names):
            raise SpecError(f"arm names must be distinct, got {names}")
        roles = [a.role for a in arms]
        if len(set(roles)) != len(roles):
            raise SpecError(f"arm roles must be distinct (one right, one left), got {dict(zip(names, roles))}")
        arms = tuple(sorted(arms, key=lambda a: ARMS.index(a.role)))
        object.__setattr__(self, "arms", arms)
        if self.expected_dof is not None:
            for a in arms:
                if a.dof != self.expected_dof:
                    raise SpecError(
                        f"arm {a.name!r} lists {a.dof} joints {a.joints}, but the spec expects {self.expected_dof}"
                    )
        all_joints = [j for a in arms for j in a.joints + a.gripper_joints]
        dup = sorted({j for j in all_joints if all_joints.count(j) > 1})
        if dup:
            raise SpecError(f"joints used by more than one arm or role: {dup}")
        for key in ("state_columns", "action_columns"):
            v = getattr(self, key)
            if v is not None:
                object.__setattr__(self, key, tuple(None if c in (None, "") else str(c) for c in v))
        self.layout()  # validates the column maps

    # ---- layout -----------------------------------------------------------------------------------------
    @property
    def arm_names(self) -> tuple[str, ...]:
        """The roles ("right" / "left") of the arms, in [right, left] order: the model's arm slots."""
        return tuple(a.role for a in self.arms)

    @property
    def n_arms(self) -> int:
        return len(self.arms)

    def arm(self, name: str) -> ArmSpec:
        """The arm with this role or name."""
        for a in self.arms:
            if name in (a.role, a.name):
                return a
        raise SpecError(f"this robot has no arm {name!r}; arms: {[(a.name, a.role) for a in self.arms]}")

    @property
    def state_order(self) -> tuple[str, ...]:
        """Arm roles in the default state vector order: left first (SPEC: [q_L, g_L, q_R, g_R])."""
        return tuple(r for r in STATE_ARM_ORDER if r in self.arm_names)

    def default_columns(self) -> tuple[str, ...]:
        """The SPEC column layout [q_L, g_L, q_R, g_R] of this robot's joints (the default of `state_columns`)."""
        cols: list[str] = []
        for role in self.state_order:
            a = self.arm(role)
            cols += list(a.joints) + ([a.gripper_column] if a.has_gripper else [])
        return tuple(cols)

    def _column_indices(self, columns: Sequence[str | None], key: str) -> dict[str, int]:
        """entity name -> column index, checking every name and that each spec entity appears exactly once."""
        known = {j for a in self.arms for j in a.joints} | {a.gripper_column for a in self.arms if a.has_gripper}
        where: dict[str, int] = {}
        for i, c in enumerate(columns):
            if c is None:
                continue
            if c not in known:
                grips = [a.gripper_column for a in self.arms if a.has_gripper]
                raise SpecError(
                    f"{key}[{i}] = {c!r} is neither a joint of the spec's arms nor a gripper column "
                    f"({sorted(j for a in self.arms for j in a.joints)} + {grips}; null for an unused column)"
                )
            if c in where:
                raise SpecError(f"{key}: {c!r} appears twice (columns {where[c]} and {i})")
            where[c] = i
        missing = sorted(known - set(where))
        if missing:
            raise SpecError(f"{key} ({len(columns)} columns) does not place {missing}")
        return where

    def layout(self) -> StateLayout:
        """The dataset state / action vector layout this spec describes (`amc_jax.conventions.StateLayout`)."""
        cols = tuple(self.default_columns() if self.state_columns is None else self.state_columns)
        where = self._column_indices(cols, "state_columns")
        joints = tuple(tuple(where[j] for j in self.arm(r).joints) if r in self.arm_names else () for r in ARMS)
        grips = tuple(
            where[self.arm(r).gripper_column] if r in self.arm_names and self.arm(r).has_gripper else None for r in ARMS
        )
        action = None
        if self.action_columns is not None:
            aw = self._column_indices(self.action_columns, "action_columns")
            action = tuple(None if c is None else aw[c] for c in cols)
        return StateLayout(len(cols), arm_joints=joints, grippers=grips, action_columns=action, names=tuple(cols))

    @property
    def state_dim(self) -> int:
        return self.layout().state_dim

    @property
    def arm_joints_dim(self) -> int:
        return sum(a.dof for a in self.arms)

    def state_slices(self) -> dict[str, tuple[slice, slice | None]]:
        """Per arm role: (slice of its joints, slice of its gripper value or None) in the state vector (layouts whose
        arm joints are contiguous only; `layout()` describes any)."""
        lay = self.layout()
        out = {}
        for role in self.state_order:
            g = lay.grippers[ARMS.index(role)]
            out[role] = (lay.joint_slice(role), None if g is None else slice(g, g + 1))
        return out

    def arm_joint_slices(self) -> dict[str, slice]:
        """Per arm: slice of its joints in the state vector (grippers skipped)."""
        return {k: v[0] for k, v in self.state_slices().items()}

    # ---- serialisation ----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RobotSpec:
        if not isinstance(d, dict) or "arms" not in d:
            raise SpecError(f"a robot spec needs an 'arms' list; got keys {sorted(d) if isinstance(d, dict) else d}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SpecError(f"unknown robot spec keys {unknown}; known: {sorted(known)}")
        arm_fields = {f.name for f in dataclasses.fields(ArmSpec)}
        arms = []
        for a in d["arms"]:
            bad = sorted(set(a) - arm_fields)
            if bad:
                raise SpecError(f"unknown arm spec keys {bad}; known: {sorted(arm_fields)}")
            if "tcp_offset" not in a:
                log.warning(
                    "robot spec: arm %r gives no tcp_offset; using 0.20 m along +z of %r (the built-in robot's TCP): "
                    "give tcp_offset (m, in the TCP body's frame) and tool_axis for your tool",
                    a.get("name"), a.get("tcp_body"),
                )  # fmt: skip
            arms.append(ArmSpec(**a))
        return cls(arms=tuple(arms), **{k: v for k, v in d.items() if k != "arms"})

    @classmethod
    def from_json(cls, text: str) -> RobotSpec:
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_file(cls, path: str | Path) -> RobotSpec:
        """A `.json` file holding `to_dict()`'s layout, or a `.py` file defining `SPEC` (RobotSpec or dict)
        or `get_spec()`. A spec file may also name its model: `"model": "robot.xml"` (JSON) or `MODEL = ...`
        (Python); see `load_spec_and_model`."""
        return load_spec_and_model(path)[0]


def load_spec_and_model(path: str | Path) -> tuple[RobotSpec, Path | None]:
    """Read a spec file (JSON or Python) and the model path it names (relative to the file), if any."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"robot spec file {str(path)!r} does not exist")
    model = None
    if path.suffix == ".json":
        d = json.loads(path.read_text())
        if not isinstance(d, dict):
            raise SpecError(f"{path}: expected a JSON object")
        model = d.pop("model", None)
        spec = RobotSpec.from_dict(d)
    elif path.suffix == ".py":
        ns = runpy.run_path(str(path))
        obj = ns["get_spec"]() if "get_spec" in ns else ns.get("SPEC")
        if obj is None:
            raise SpecError(f"{path}: define SPEC (a RobotSpec or dict) or get_spec()")
        if isinstance(obj, dict):
            obj = dict(obj)
            model = obj.pop("model", None)
            obj = RobotSpec.from_dict(obj)
        if not isinstance(obj, RobotSpec):
            raise SpecError(f"{path}: SPEC must be a RobotSpec or dict, got {type(obj).__name__}")
        spec = obj
        model = ns.get("MODEL", model)
    else:
        raise SpecError(f"robot spec file {str(path)!r}: expected a .json or .py file")
    if model is not None:
        model = Path(model)
        if not model.is_absolute():
            model = path.parent / model
    return spec, model
