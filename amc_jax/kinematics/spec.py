"""Robot description for FK and labels: which joints form each arm, where its TCP is, where the base is.

`RobotSpec` is a frozen dataclass of names only (no model), so configs and CLIs can carry it; `Robot`
(`amc_jax.kinematics.robot`) checks it against an MJCF/URDF and builds the FK.

Conventions (WORKSPACE.md): arms are stored and returned in the order [right, left]; the robot state
vector is laid out per the SPEC as [q_L, g_L, q_R, g_R], generalised to any DoF per arm. An arm without a
gripper has no g slot. A single-arm robot's state is [q, g].
"""

from __future__ import annotations

import dataclasses
import json
import runpy
from collections.abc import Sequence
from pathlib import Path

from amc_jax.atoms import ARMS

__all__ = ["ArmSpec", "RobotSpec", "SpecError"]

DEFAULT_TCP_OFFSET = (0.0, 0.0, 0.20)  # SPEC section 1: 0.20 m along the last wrist link's local z


class SpecError(ValueError):
    """A robot spec that does not match its model file, or is malformed."""


@dataclasses.dataclass(frozen=True)
class ArmSpec:
    """One arm.

    name: "right" or "left".
    joints: the arm's hinge/slide joints, proximal to distal (any count).
    tcp_body: the body whose frame carries the TCP (the last wrist link).
    tcp_offset: TCP position in `tcp_body`'s frame (m).
    gripper_joints: finger joints set together from the gripper value g (empty: no gripper, no g slot).
    gripper_range: joint positions (closed, open) for g = 0 and g = 1; None takes the first gripper joint's range.
    gripper_actuator: the actuator commanding the gripper, if any (used by simulation, not by FK).
    """

    # Sequences are accepted (a JSON spec gives lists) and stored as tuples by __post_init__, which checks lengths.
    name: str
    joints: Sequence[str]
    tcp_body: str
    tcp_offset: Sequence[float] = DEFAULT_TCP_OFFSET
    gripper_joints: Sequence[str] = ()
    gripper_range: Sequence[float] | None = None
    gripper_actuator: str | None = None

    def __post_init__(self):
        if self.name not in ARMS:
            raise SpecError(f"arm name {self.name!r} must be one of {ARMS}")
        object.__setattr__(self, "joints", tuple(self.joints))
        object.__setattr__(self, "gripper_joints", tuple(self.gripper_joints))
        object.__setattr__(self, "tcp_offset", tuple(float(x) for x in self.tcp_offset))
        if not self.joints:
            raise SpecError(f"arm {self.name!r} has no joints")
        if len(set(self.joints)) != len(self.joints):
            raise SpecError(f"arm {self.name!r} lists a joint twice: {self.joints}")
        if len(self.tcp_offset) != 3:
            raise SpecError(f"arm {self.name!r}: tcp_offset must have 3 entries, got {self.tcp_offset}")
        if self.gripper_range is not None:
            gr = tuple(float(x) for x in self.gripper_range)
            if len(gr) != 2 or gr[0] == gr[1]:
                raise SpecError(f"arm {self.name!r}: gripper_range must be (closed, open), distinct, got {gr}")
            object.__setattr__(self, "gripper_range", gr)

    @property
    def dof(self) -> int:
        return len(self.joints)

    @property
    def has_gripper(self) -> bool:
        return bool(self.gripper_joints)

    @property
    def state_dim(self) -> int:
        return self.dof + int(self.has_gripper)


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """One or two arms plus the base body; arms are kept in [right, left] order whatever order they come in.

    expected_dof: optional per-arm DoF check (e.g. 7), so a spec written for a 7-DoF arm fails loudly on a
    model whose chain is shorter.
    """

    arms: Sequence[ArmSpec]  # stored as a tuple in [right, left] order
    base_body: str = "base"
    expected_dof: int | None = None

    def __post_init__(self):
        arms = tuple(self.arms)
        if not 1 <= len(arms) <= 2:
            raise SpecError(f"a robot has one or two arms, got {len(arms)}")
        names = [a.name for a in arms]
        if len(set(names)) != len(names):
            raise SpecError(f"arm names must be distinct, got {names}")
        arms = tuple(sorted(arms, key=lambda a: ARMS.index(a.name)))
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

    # ---- layout -----------------------------------------------------------------------------------------
    @property
    def arm_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.arms)

    @property
    def n_arms(self) -> int:
        return len(self.arms)

    def arm(self, name: str) -> ArmSpec:
        for a in self.arms:
            if a.name == name:
                return a
        raise SpecError(f"this robot has no arm {name!r}; arms: {self.arm_names}")

    @property
    def state_order(self) -> tuple[str, ...]:
        """Arm order inside the state vector: left first (SPEC: [q_L, g_L, q_R, g_R])."""
        return tuple(reversed(self.arm_names))

    @property
    def state_dim(self) -> int:
        return sum(a.state_dim for a in self.arms)

    @property
    def arm_joints_dim(self) -> int:
        return sum(a.dof for a in self.arms)

    def state_slices(self) -> dict[str, tuple[slice, slice | None]]:
        """Per arm: (slice of its joints, slice of its gripper value or None) in the state vector."""
        out = {}
        i = 0
        for name in self.state_order:
            a = self.arm(name)
            q = slice(i, i + a.dof)
            i += a.dof
            g = None
            if a.has_gripper:
                g = slice(i, i + 1)
                i += 1
            out[name] = (q, g)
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
