"""`Robot`: an MJCF or URDF model checked against a `RobotSpec`, with MJX forward kinematics to the TCP.

FK (SPEC section 1, paper Sec. "An Atomic Vocabulary Fixed by Forward Kinematics"): for each arm,
  p_tcp = p_link + R_link @ offset,   R_tcp = R_link,
expressed in THAT ARM's base body frame (`ArmSpec.base_body`, default the robot's): p_b = R_base^T (p_tcp - p_base),
R_b = R_base^T R_tcp. Arms are ordered [right, left] by role. State vectors are read through the spec's
`StateLayout` (its column map), not by position.

Axis legend: `...` arbitrary leading axes (batch, horizon, ...); Q = nq of the model; A = number of arms
(1 or 2); S = the spec's state dim ([q_L, g_L, q_R, g_R] layout); J = summed arm DoF.

Compilation: the mjx.Model is a closure constant of the jitted FK (never a pytree argument). Called eagerly,
`fk` flattens the leading axes to N rows and pads N up to a bucket (powers of two from 64, then multiples
of 4096), so batch sizes within one bucket share one compiled executable; called under an outer `jit` it
runs on the traced shape directly (that trace is the caller's).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import hashlib
import io
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array
from jaxtyping import ArrayLike
from jaxtyping import Float

from amc_jax.kinematics.builtin import builtin_robot_xml
from amc_jax.kinematics.builtin import builtin_spec
from amc_jax.kinematics.spec import RobotSpec
from amc_jax.kinematics.spec import SpecError
from amc_jax.kinematics.spec import load_spec_and_model

__all__ = ["Robot", "load_model", "fk_bucket", "is_traced"]

_BUCKET_MIN = 64
_BUCKET_STEP = 4096


def fk_bucket(n: int, minimum: int = _BUCKET_MIN) -> int:
    """Padded row count for an eager call on n rows: powers of two from `minimum` (64) up to 4096, then multiples
    of 4096. Row counts in one bucket share one compiled executable."""
    if n <= minimum:
        return minimum
    if n <= _BUCKET_STEP:
        return 1 << (n - 1).bit_length()
    return -(-n // _BUCKET_STEP) * _BUCKET_STEP


def is_traced(x) -> bool:
    """True while `x` is an abstract value inside a jax transformation (jit, vmap, grad)."""
    tracer = getattr(jax.core, "Tracer", None)
    if tracer is None:  # pragma: no cover - newer jax may drop the public alias
        from jax._src.core import Tracer as tracer
    return isinstance(x, tracer)


def _import_mjx():
    # mujoco.mjx prints "Failed to import warp" lines from its optional backend.
    with contextlib.redirect_stdout(io.StringIO()):
        from mujoco import mjx
    return mjx


def _urdf_for_mujoco(text: str) -> str:
    """URDF text MuJoCo can compile without its meshes: mesh geometry is dropped, static links are kept
    (fusestatic off, so a fixed TCP/flange link stays a body), massless links get a small bound mass."""
    root = ET.fromstring(text)
    if root.tag != "robot":
        raise SpecError(f"not a URDF: root element is <{root.tag}>, expected <robot>")
    for link in root.iter("link"):
        for kind in ("visual", "collision"):
            for el in list(link.findall(kind)):
                if el.find("geometry/mesh") is not None:
                    link.remove(el)
    for el in list(root.findall("mujoco")):
        root.remove(el)
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(
        mj,
        "compiler",
        {"discardvisual": "true", "fusestatic": "false", "boundmass": "1e-4", "boundinertia": "1e-8"},
    )
    return ET.tostring(root, encoding="unicode")


def load_model(path: str | Path) -> tuple[mujoco.MjModel, str]:
    """Load an MJCF (.xml) or URDF (.urdf) file; returns the model and the sha256 of the file's bytes."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"robot model file {str(path)!r} does not exist")
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    text = data.decode()
    is_urdf = path.suffix.lower() == ".urdf" or re.search(r"<robot[\s>]", text) is not None
    try:
        if is_urdf:
            model = mujoco.MjModel.from_xml_string(_urdf_for_mujoco(text))
        else:
            model = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:  # mujoco raises ValueError with the compiler's message
        raise SpecError(f"MuJoCo could not compile {path}: {e}") from e
    return model, digest


def _names(m: mujoco.MjModel, obj, count: int) -> list[str]:
    return [mujoco.mj_id2name(m, obj, i) or f"<unnamed {i}>" for i in range(count)]


def _listing(names: list[str], limit: int = 60) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


class Robot:
    """A kinematic model plus spec. Build with `Robot.from_file(path, spec)`, `Robot(model, spec)` or
    `Robot.builtin()`; `Robot.from_spec_arg("builtin" | "spec.json" | "spec.py", model=None)` serves CLIs."""

    def __init__(self, model: mujoco.MjModel, spec: RobotSpec, model_hash: str | None = None):
        self.model = model
        self.spec = spec
        self.model_hash = model_hash
        self._validate()
        self._mjx_model = None
        self._mjx_data = None
        self._fk_flat_jit = None
        self.trace_count = 0  # times the FK body was traced (tests use it to check retracing)

    # ---- construction --------------------------------------------------------------------------------------
    @classmethod
    def from_file(cls, path: str | Path, spec: RobotSpec) -> Robot:
        model, digest = load_model(path)
        return cls(model, spec, model_hash=digest)

    @classmethod
    def builtin(cls, shared: bool = True) -> Robot:
        """The built-in robot. shared=True returns one process-wide instance, so every caller reuses its
        compiled FK (do not mutate its `.model`; take `shared=False` for a private copy)."""
        if shared:
            return _builtin_shared()
        return cls.from_file(builtin_robot_xml(), builtin_spec())

    @classmethod
    def from_spec_arg(cls, arg: str, model: str | Path | None = None) -> Robot:
        """ "builtin", or a spec file (.json / .py) that names its model (or pass `model`)."""
        if arg == "builtin":
            if model is not None:
                return cls.from_file(model, builtin_spec())
            return cls.builtin()
        spec, spec_model = load_spec_and_model(arg)
        model = model if model is not None else spec_model
        if model is None:
            raise SpecError(f'robot spec {arg!r} names no model file: add "model": "path.xml" or pass a model')
        return cls.from_file(model, spec)

    def _validate(self) -> None:
        m, spec = self.model, self.spec
        joints = _names(m, mujoco.mjtObj.mjOBJ_JOINT, m.njnt)
        bodies = _names(m, mujoco.mjtObj.mjOBJ_BODY, m.nbody)
        if spec.base_body not in bodies:
            raise SpecError(f"base body {spec.base_body!r} not in the model; the model has bodies: {_listing(bodies)}")
        self._base_id = bodies.index(spec.base_body)
        self.layout = spec.layout()
        self._base_ids = []
        one_dof = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        self._arm_qadr: dict[str, np.ndarray] = {}
        self._grip_qadr: dict[str, np.ndarray] = {}
        self._grip_lo: dict[str, np.ndarray] = {}
        self._grip_hi: dict[str, np.ndarray] = {}
        self._tcp_ids = []
        for arm in spec.arms:
            base = arm.base_body or spec.base_body
            if base not in bodies:
                raise SpecError(
                    f"base_body {base!r} of arm {arm.name!r} is not in the model; the model has bodies: "
                    f"{_listing(bodies)}"
                )
            self._base_ids.append(bodies.index(base))
            for role, names in (("joint", arm.joints), ("gripper joint", arm.gripper_joints)):
                for j in names:
                    if j not in joints:
                        raise SpecError(
                            f"unknown {role} {j!r} for arm {arm.name!r}; the model has joints: {_listing(joints)}"
                        )
                    if int(m.jnt_type[joints.index(j)]) not in one_dof:
                        raise SpecError(f"{role} {j!r} for arm {arm.name!r} is not a hinge or slide joint")
            if arm.tcp_body not in bodies:
                raise SpecError(
                    f"missing link: TCP body {arm.tcp_body!r} for arm {arm.name!r} is not in the model; "
                    f"the model has bodies: {_listing(bodies)}"
                )
            tcp = bodies.index(arm.tcp_body)
            self._check_chain(arm, tcp, joints, bodies, self._base_ids[-1])
            if arm.gripper_actuator is not None:
                actuators = _names(m, mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu)
                if arm.gripper_actuator not in actuators:
                    raise SpecError(
                        f"unknown gripper actuator {arm.gripper_actuator!r} for arm {arm.name!r}; the model has "
                        f"actuators: {_listing(actuators)}"
                    )
            self._tcp_ids.append(tcp)
            self._arm_qadr[arm.role] = np.array([m.jnt_qposadr[joints.index(j)] for j in arm.joints])
            if arm.gripper_joints:
                gid = [joints.index(j) for j in arm.gripper_joints]
                self._grip_qadr[arm.role] = np.array([m.jnt_qposadr[i] for i in gid])
                ranges = arm.gripper_ranges()
                if ranges is None:  # each finger joint its own range: a mirrored finger moves the other way
                    unlimited = [arm.gripper_joints[k] for k, i in enumerate(gid) if not m.jnt_limited[i]]
                    if unlimited:
                        raise SpecError(
                            f"gripper joints {unlimited} of arm {arm.name!r} have no range; "
                            "give gripper_range=(closed, open) (or one pair per finger joint) in the spec"
                        )
                    ranges = tuple((float(m.jnt_range[i][0]), float(m.jnt_range[i][1])) for i in gid)
                self._grip_lo[arm.role] = np.array([r[0] for r in ranges])
                self._grip_hi[arm.role] = np.array([r[1] for r in ranges])
        self._tcp_ids = np.array(self._tcp_ids)
        self._base_ids = np.array(self._base_ids)
        self._offsets = np.array([a.tcp_offset for a in spec.arms], dtype=np.float64)

    def _check_chain(self, arm, tcp: int, joints: list[str], bodies: list[str], base_id: int) -> None:
        """The arm's joints must be exactly the joints between its base body and the TCP body."""
        m = self.model

        def up(b):
            path = [b]
            while b > 0:
                b = int(m.body_parentid[b])
                path.append(b)
            return path  # b, parent, ..., world

        up_tcp, up_base = up(tcp), up(base_id)
        base_name = bodies[base_id]
        lca = next(b for b in up_tcp if b in set(up_base))
        tcp_path = set(up_tcp[: up_tcp.index(lca)])
        base_path = set(up_base[: up_base.index(lca)])
        chain = [joints[j] for j in range(m.njnt) if int(m.jnt_bodyid[j]) in tcp_path]
        for j in arm.joints:
            jb = int(m.jnt_bodyid[joints.index(j)])
            if jb not in tcp_path:
                raise SpecError(
                    f"joint {j!r} of arm {arm.name!r} does not move its TCP body {arm.tcp_body!r} relative to the base "
                    f"{base_name!r} (it sits on body {bodies[jb]!r}); the chain from base to TCP has "
                    f"joints: {chain}"
                )
        between = [joints[j] for j in range(m.njnt) if int(m.jnt_bodyid[j]) in base_path]
        if between:
            raise SpecError(
                f"base body {base_name!r} moves relative to arm {arm.name!r}'s chain through joints {between}"
            )
        unlisted = [j for j in chain if j not in arm.joints]
        if unlisted:
            raise SpecError(
                f"arm {arm.name!r} lists {arm.dof} joints, but its chain from {base_name!r} to "
                f"{arm.tcp_body!r} has {len(chain)}: {chain}; missing from the spec: {unlisted}"
            )
        order = [chain.index(j) for j in arm.joints]
        if order != sorted(order):
            raise SpecError(f"arm {arm.name!r}: list joints proximal to distal, i.e. {chain}; got {list(arm.joints)}")

    # ---- layout helpers ------------------------------------------------------------------------------------
    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def arm_names(self) -> tuple[str, ...]:
        return self.spec.arm_names

    def arm_qpos_indices(self, arm: str) -> np.ndarray:
        """qpos addresses of one arm's joints (by role or name), proximal to distal."""
        return self._arm_qadr[self.spec.arm(arm).role].copy()

    def arm_joint_slices(self) -> dict[str, slice]:
        return self.spec.arm_joint_slices()

    def state_limits(
        self, joint_margin: float = 0.0, gripper_margin: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
        """Per state column (the spec's layout): [lo, hi] and a name. A joint column gets its model joint's range
        widened by `joint_margin` (unlimited joint: +-inf), a gripper column [0, 1] widened by `gripper_margin`, a
        column the robot does not use +-inf."""
        m, lay = self.model, self.layout
        lo, hi = np.full(lay.state_dim, -np.inf), np.full(lay.state_dim, np.inf)
        names = [f"column {i} (unused)" for i in range(lay.state_dim)]
        for role in lay.arms:
            arm = next(a for a in self.spec.arms if a.role == role)
            for i, joint in zip(lay.joint_dims(role), arm.joints):
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
                if m.jnt_limited[j]:
                    lo[i], hi[i] = m.jnt_range[j][0] - joint_margin, m.jnt_range[j][1] + joint_margin
                names[i] = joint
            if lay.has_gripper(role):
                g = lay.gripper_dim(role)
                lo[g], hi[g], names[g] = -gripper_margin, 1.0 + gripper_margin, arm.gripper_column
        return lo, hi, tuple(names)

    def qpos_from_state(self, state: Float[ArrayLike, "... S"], qpos0=None) -> Float[Array, "... Q"]:
        """Model qpos from a state vector in the spec's column layout (`self.layout`); other joints keep `qpos0`
        (default model qpos0), columns the layout does not use are ignored.

        Finger joint k gets closed_k + g * (open_k - closed_k) (each finger joint its own range)."""
        state = jnp.asarray(state)
        lay = self.layout
        self._check_last(state, lay.state_dim, "state")
        base = jnp.asarray(self.model.qpos0 if qpos0 is None else qpos0, dtype=state.dtype)
        qpos = jnp.broadcast_to(base, state.shape[:-1] + (self.nq,))
        for role in lay.arms:
            qpos = qpos.at[..., self._arm_qadr[role]].set(state[..., lay.joint_dims(role)])
            if lay.has_gripper(role) and role in self._grip_qadr:
                lo = jnp.asarray(self._grip_lo[role], state.dtype)
                hi = jnp.asarray(self._grip_hi[role], state.dtype)
                g = state[..., lay.gripper_dim(role), None]
                qpos = qpos.at[..., self._grip_qadr[role]].set(lo + g * (hi - lo))
        return qpos

    def qpos_from_arm_joints(self, q: Float[ArrayLike, "... J"], qpos0=None) -> Float[Array, "... Q"]:
        """Model qpos from arm joints only, in state order without grippers ([q_L, q_R])."""
        q = jnp.asarray(q)
        self._check_last(q, self.spec.arm_joints_dim, "arm-joint vector")
        base = jnp.asarray(self.model.qpos0 if qpos0 is None else qpos0, dtype=q.dtype)
        qpos = jnp.broadcast_to(base, q.shape[:-1] + (self.nq,))
        i = 0
        for name in self.spec.state_order:
            n = len(self._arm_qadr[name])
            qpos = qpos.at[..., self._arm_qadr[name]].set(q[..., i : i + n])
            i += n
        return qpos

    def state_from_qpos(self, qpos: Float[ArrayLike, "... Q"]) -> Float[Array, "... S"]:
        """Inverse of `qpos_from_state` (g read from the first finger joint; unused columns 0)."""
        qpos = jnp.asarray(qpos)
        self._check_last(qpos, self.nq, "qpos")
        lay = self.layout
        out = jnp.zeros(qpos.shape[:-1] + (lay.state_dim,), qpos.dtype)
        for role in lay.arms:
            out = out.at[..., lay.joint_dims(role)].set(qpos[..., self._arm_qadr[role]])
            if lay.has_gripper(role) and role in self._grip_qadr:
                lo, hi = self._grip_lo[role][0], self._grip_hi[role][0]
                out = out.at[..., lay.gripper_dim(role)].set((qpos[..., self._grip_qadr[role][0]] - lo) / (hi - lo))
        return out

    def qpos_from_any(self, x: Float[ArrayLike, "... D"]) -> Float[Array, "... Q"]:
        """qpos from a state vector (S), an arm-joint vector (J) or a full qpos (Q), chosen by the last dim."""
        x = jnp.asarray(x)
        d = x.shape[-1] if x.ndim else None
        if d == self.layout.state_dim:
            return self.qpos_from_state(x)
        if d == self.spec.arm_joints_dim:
            return self.qpos_from_arm_joints(x)
        if d == self.nq:
            return x
        raise SpecError(
            f"last dim {d} matches neither the state ({self.layout.state_dim}, the spec's state_columns), the arm "
            f"joints ({self.spec.arm_joints_dim}) nor qpos ({self.nq}) of this robot"
        )

    @staticmethod
    def _check_last(x, n: int, what: str) -> None:
        if x.ndim == 0 or x.shape[-1] != n:
            raise SpecError(f"{what} must have last dim {n} for this robot, got shape {tuple(x.shape)}")

    # ---- FK ------------------------------------------------------------------------------------------------
    @property
    def mjx_model(self):
        if self._mjx_model is None:
            mjx = _import_mjx()
            # FK needs no contacts; a collision-free copy lets put_model accept any geometry pairs.
            m = copy.deepcopy(self.model)
            m.geom_contype[:] = 0
            m.geom_conaffinity[:] = 0
            # Built concretely even when first touched inside a trace, so the cached arrays never hold tracers.
            with jax.ensure_compile_time_eval():
                self._mjx_model = mjx.put_model(m, impl="jax")
                self._mjx_data = mjx.make_data(self._mjx_model, impl="jax")
        return self._mjx_model

    def _fk_rows(self, qpos: Float[ArrayLike, "N Q"]) -> tuple[Float[Array, "N A 3"], Float[Array, "N A 3 3"]]:
        self.trace_count += 1
        mjx = _import_mjx()
        mx = self.mjx_model
        d0 = self._mjx_data
        tcp_ids = jnp.asarray(self._tcp_ids)
        base_ids = jnp.asarray(self._base_ids)

        def one(q):
            d = mjx.kinematics(mx, d0.replace(qpos=q.astype(d0.qpos.dtype)))
            return d.xpos, d.xmat

        xpos, xmat = jax.vmap(one)(qpos)
        offsets = jnp.asarray(self._offsets, dtype=xpos.dtype)
        p_link, r_link = xpos[:, tcp_ids], xmat[:, tcp_ids]
        p_tcp = p_link + jnp.einsum("naij,aj->nai", r_link, offsets)
        p_base, r_base = xpos[:, base_ids], xmat[:, base_ids]  # each arm's own base frame
        pos = jnp.einsum("naji,naj->nai", r_base, p_tcp - p_base)
        rot = jnp.einsum("naji,najk->naik", r_base, r_link)
        return pos, rot

    def _compiled(self):
        if self._fk_flat_jit is None:
            self._fk_flat_jit = jax.jit(self._fk_rows)
        return self._fk_flat_jit

    def fk(self, qpos: Float[ArrayLike, "... Q"]) -> tuple[Float[Array, "... A 3"], Float[Array, "... A 3 3"]]:
        """TCP position and rotation per arm in the base frame, arms [right, left]; any leading axes.

        Accepts full qpos (Q), a state vector (S) or an arm-joint vector (J), chosen by the last dim."""
        qpos = self.qpos_from_any(qpos)
        lead = qpos.shape[:-1]
        flat = qpos.reshape((-1, self.nq))
        n = flat.shape[0]
        if is_traced(flat):
            pos, rot = self._fk_rows(flat)
        else:
            nb = fk_bucket(n)
            if nb != n:
                flat = jnp.concatenate([flat, jnp.broadcast_to(flat[:1], (nb - n, self.nq))], axis=0)
            pos, rot = self._compiled()(flat)
            pos, rot = pos[:n], rot[:n]
        a = self.spec.n_arms
        return pos.reshape(lead + (a, 3)), rot.reshape(lead + (a, 3, 3))

    def fk_numpy(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reference FK from full qpos with MuJoCo's C `mj_kinematics` and float64 numpy (same outputs as `fk`)."""
        qpos = np.asarray(qpos, dtype=np.float64)
        self._check_last(qpos, self.nq, "qpos")
        lead = qpos.shape[:-1]
        flat = qpos.reshape(-1, self.nq).astype(np.float64)
        d = mujoco.MjData(self.model)
        a = self.spec.n_arms
        pos = np.zeros((flat.shape[0], a, 3))
        rot = np.zeros((flat.shape[0], a, 3, 3))
        for i, q in enumerate(flat):
            d.qpos[:] = q
            mujoco.mj_kinematics(self.model, d)
            for k, b in enumerate(self._tcp_ids):
                rb = d.xmat[self._base_ids[k]].reshape(3, 3)
                pb = d.xpos[self._base_ids[k]]
                r = d.xmat[b].reshape(3, 3)
                pos[i, k] = rb.T @ (d.xpos[b] + r @ self._offsets[k] - pb)
                rot[i, k] = rb.T @ r
        return pos.reshape(lead + (a, 3)), rot.reshape(lead + (a, 3, 3))

    def __repr__(self) -> str:
        arms = ", ".join(f"{a.name} ({a.role}): {a.dof} DoF -> {a.tcp_body}" for a in self.spec.arms)
        return f"Robot(nq={self.nq}, base={self.spec.base_body!r}, arms=[{arms}])"


@functools.cache
def _builtin_shared() -> Robot:
    return Robot.builtin(shared=False)
