"""Differential inverse kinematics for the scripted experts: damped least squares with joint limits.

`ArmIK` keeps a private `MjData` so that solving never disturbs the simulation; FK and Jacobians come from MuJoCo's
C API (`mj_kinematics`, `mj_comPos`, `mj_jac`). Poses are in the robot base frame; the TCP is the point TCP_OFFSET
along link7's local z and the TCP orientation is link7's frame (the `{arm}_tcp_site` marks the same point).

DLS step (Nakamura & Hanafusa; Wampler): dq = J^T (J J^T + lambda^2 I)^-1 e with e = [p* - p; log(R* R^T)]
(spatial rotation error, as the FK labels use, SPEC section 2); joints are clamped to their ranges after each step
and a clamped joint is frozen for the rest of that step (active-set), so the remaining joints take up the error.

Axis legend: J joints of one arm (7).
"""

from __future__ import annotations

import os
import sys

# Headless Linux: offscreen EGL (stack.md). MuJoCo fixes its GL backend when first imported, so set it first.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from jaxtyping import Float

from amc_jax.sim.scene import TCP_OFFSET
from amc_jax.sim.scene import SceneInfo


def rotation_log(R: Float[np.ndarray, "3 3"]) -> Float[np.ndarray, "3"]:
    """Rotation vector w with exp([w]x) = R (numerically safe near 0 and pi)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    if q[0] < 0:
        q = -q
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


def rotation_exp(w: Float[np.ndarray, "3"]) -> Float[np.ndarray, "3 3"]:
    w = np.asarray(w, dtype=np.float64)
    th = float(np.linalg.norm(w))
    q = np.array([1.0, 0, 0, 0])
    if th > 0:
        q = np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * w / th])
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def _quat(R) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


def slerp(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    d = float(np.dot(q0, q1))
    if d < 0:  # take the short way round
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - s) * th) * q0 + np.sin(s * th) * q1) / np.sin(th)


def interpolate_pose(p0, R0, p1, R1, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """n poses from (p0, R0) to (p1, R1): straight line + slerp at s = 1/n, 2/n, ..., 1 (the start excluded)."""
    if n < 1:
        raise ValueError(f"interpolate_pose needs n >= 1, got {n}")
    q0, q1 = _quat(R0), _quat(R1)
    out = []
    for i in range(1, n + 1):
        s = i / n
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, slerp(q0, q1, s))
        out.append(((1 - s) * np.asarray(p0, float) + s * np.asarray(p1, float), R.reshape(3, 3)))
    return out


class ArmIK:
    """DLS differential IK for one arm at a time, on a private MjData copy of `model`."""

    def __init__(
        self,
        model: mujoco.MjModel,
        info: SceneInfo,
        *,
        damping: float = 0.02,
        max_iters: int = 200,
        pos_tol: float = 1e-4,
        rot_tol: float = 1e-3,
        max_step: float = 0.25,
        limit_margin: float = 1e-3,
    ):
        self.model = model
        self.info = info
        self.data = mujoco.MjData(model)
        self.damping = damping
        self.max_iters = max_iters
        self.pos_tol = pos_tol
        self.rot_tol = rot_tol
        self.max_step = max_step
        self.limit_margin = limit_margin
        self.last_error = (np.inf, np.inf)  # (position m, rotation rad) of the last solve
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def _arm(self, arm: str):
        if arm not in self.info.arms:
            raise ValueError(f"unknown arm {arm!r}; expected one of {tuple(self.info.arms)}")
        return self.info.arms[arm]

    def _set(self, arm: str, q: np.ndarray) -> None:
        ids = self._arm(arm)
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (len(ids.qpos_adr),):
            raise ValueError(f"{arm} arm joint vector must have shape ({len(ids.qpos_adr)},), got {q.shape}")
        # Everything else at qpos0: mj_jac works relative to the root subtree's centre of mass, which includes the
        # other arm, so its joints would leak into the last bits of a Jacobian (and of every IK solution after it).
        self.data.qpos[:] = self.model.qpos0
        self.data.qpos[ids.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)

    def _base(self) -> tuple[np.ndarray, np.ndarray]:
        b = self.info.base_body
        return self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy()

    def _tcp_world(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        ids = self._arm(arm)
        R = self.data.xmat[ids.link7].reshape(3, 3).copy()
        return self.data.xpos[ids.link7] + TCP_OFFSET * R[:, 2], R

    def fk(self, arm: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP (position (3,), rotation (3, 3)) in the base frame for arm joints q (7,)."""
        self._set(arm, q)
        pb, Rb = self._base()
        p, R = self._tcp_world(arm)
        return Rb.T @ (p - pb), Rb.T @ R

    def jacobian(self, arm: str, q: np.ndarray) -> Float[np.ndarray, "6 J"]:
        """[J_p; J_w] (6, 7) of the TCP in the base frame (spatial angular velocity)."""
        self._set(arm, q)
        return self._jac(arm)

    def _jac(self, arm: str) -> np.ndarray:
        ids = self._arm(arm)
        p, _ = self._tcp_world(arm)
        mujoco.mj_jac(self.model, self.data, self._jacp, self._jacr, p, ids.link7)
        _, Rb = self._base()
        return np.concatenate([Rb.T @ self._jacp[:, ids.dof_adr], Rb.T @ self._jacr[:, ids.dof_adr]], axis=0)

    def solve(
        self,
        arm: str,
        target_pos,
        target_rot=None,
        q_init=None,
        *,
        max_iters: int | None = None,
    ) -> np.ndarray:
        """Arm joints (7,) whose TCP reaches target_pos (and target_rot (3, 3) if given), within the joint limits.

        Starts from q_init (default: the current private-data configuration); returns the best iterate found and
        stores its residual in `last_error` (check it when the target may be unreachable).
        """
        ids = self._arm(arm)
        lo = ids.joint_range[:, 0] + self.limit_margin
        hi = ids.joint_range[:, 1] - self.limit_margin
        q = self.data.qpos[ids.qpos_adr].copy() if q_init is None else np.asarray(q_init, dtype=np.float64).copy()
        q = np.clip(q, lo, hi)
        pt = np.asarray(target_pos, dtype=np.float64)
        Rt = None if target_rot is None else np.asarray(target_rot, dtype=np.float64)
        if pt.shape != (3,) or (Rt is not None and Rt.shape != (3, 3)):
            raise ValueError(
                f"target_pos must be (3,) and target_rot (3, 3) or None;"
                f" got {pt.shape}, {None if Rt is None else Rt.shape}"
            )
        best = (np.inf, q.copy(), (np.inf, np.inf))
        for _ in range(max_iters or self.max_iters):
            p, R = self.fk(arm, q)
            ep = pt - p
            er = rotation_log(Rt @ R.T) if Rt is not None else np.zeros(3)
            perr, rerr = float(np.linalg.norm(ep)), float(np.linalg.norm(er))
            score = perr + 0.1 * rerr
            if score < best[0]:
                best = (score, q.copy(), (perr, rerr))
            if perr < self.pos_tol and (Rt is None or rerr < self.rot_tol):
                break
            J = self._jac(arm)
            e = np.concatenate([ep, er])
            if Rt is None:
                J, e = J[:3], e[:3]
            free = np.ones(len(q), dtype=bool)
            for _pass in range(3):  # active set: joints pinned at a limit and pushed outward stop moving
                Jf = J[:, free]
                dq_f = Jf.T @ np.linalg.solve(Jf @ Jf.T + self.damping**2 * np.eye(len(e)), e)
                dq = np.zeros_like(q)
                dq[free] = dq_f
                pinned = ((q <= lo + 1e-9) & (dq < 0)) | ((q >= hi - 1e-9) & (dq > 0))
                if not pinned[free].any():
                    break
                free &= ~pinned
                if not free.any():
                    break
            n = float(np.linalg.norm(dq))
            if n > self.max_step:
                dq *= self.max_step / n
            q = np.clip(q + dq, lo, hi)
        self.last_error = best[2]
        return best[1]
