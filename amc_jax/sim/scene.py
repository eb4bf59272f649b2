"""The built-in world: the dual-arm robot (kinematics helper's MJCF), a floor, a table, lights and three cameras.

`build_scene(task, layout)` loads the robot MJCF into an `mujoco.MjSpec`, tunes its physics (timestep 1/480 s),
adds the table and lights, lets the task add its objects, and compiles. `SceneInfo` carries the name -> index
lookups every other sim module uses, so nothing else indexes qpos/ctrl/sensordata by hand.

World layout (metres, world frame = robot base frame; the body `base` sits at the origin): x forward, y left, z up.
The arms are mounted at z = 0.78 at x = 0.12, y = -/+0.25 (right / left). The table top is at TABLE_TOP_Z = 0.76,
spanning x in [TABLE_X0, TABLE_X1], y in [-TABLE_HALF_Y, TABLE_HALF_Y].

State layout (SPEC): [q_L(7), g_L, q_R(7), g_R]; g in [0, 1], 1 = fully open (`amc_jax.conventions.StateLayout`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

# Headless Linux: offscreen EGL (stack.md). MuJoCo fixes its GL backend when first imported, so set it first.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from amc_jax import conventions  # noqa: E402
from amc_jax.sim.tasks.base import Layout  # noqa: E402
from amc_jax.sim.tasks.base import Task  # noqa: E402

ROBOT_XML = Path(__file__).resolve().parents[1] / "kinematics" / "assets" / "amc_dual_arm.xml"

# The conventions under the names the sim modules use (the built-in robot's layout).
ARMS = conventions.ARMS  # WORKSPACE arm order for pairs; the state vector uses the SPEC order instead
STATE_ARM_ORDER = conventions.STATE_ARM_ORDER  # [q_L, g_L, q_R, g_R]
LAYOUT = conventions.StateLayout.builtin()
NUM_ARM_JOINTS = LAYOUT.joints_per_arm
STATE_DIM = LAYOUT.state_dim
ACTION_DIM = conventions.ACTION_DIM  # the pi0.5 action interface; the first 16 entries drive the robot

TIMESTEP = 1.0 / 480.0
CONTROL_HZ = conventions.CONTROL_HZ
WRENCH_HZ = conventions.WRENCH_HZ
WRENCH_PER_STEP = conventions.SAMPLES_PER_FRAME  # 4 wrench samples per control step

TCP_OFFSET = 0.20  # m along link7's local z (SPEC section 1)
TABLE_TOP_Z = 0.76
TABLE_X0, TABLE_X1 = 0.24, 0.98
TABLE_HALF_Y = 0.62
TABLE_THICKNESS = 0.04

CAMERAS = {view: f"{view}_cam" for view in conventions.CAMERAS}  # view -> MJCF camera (WORKSPACE "built-in robot")

# Home configuration per arm (rad): TCP 0.28 m above the table at x = 0.55, y = -/+0.25, fingers pointing down,
# hand frame as the Panda's ready pose. Found with ArmIK (tests/sim/test_sim_core.py checks the pose by FK).
_HOME = np.array([0.0, -0.24399, 0.0, -2.55941, 0.0, 2.31542, np.pi / 4])
HOME_Q = {"right": _HOME.copy(), "left": _HOME.copy()}
HOME_TCP = {"right": np.array([0.55, -0.25, TABLE_TOP_Z + 0.28]), "left": np.array([0.55, 0.25, TABLE_TOP_Z + 0.28])}
# TCP orientation at home (base frame): link7 z down, x at -45 deg about z.
_C = float(np.sqrt(0.5))
HOME_R = np.array([[_C, -_C, 0.0], [-_C, -_C, 0.0], [0.0, 0.0, -1.0]])


@dataclasses.dataclass(frozen=True)
class ArmIds:
    """Indices of one arm in the compiled model."""

    joint_ids: np.ndarray  # (7,) joint ids
    qpos_adr: np.ndarray  # (7,)
    dof_adr: np.ndarray  # (7,)
    act_ids: np.ndarray  # (7,) position actuators
    joint_range: np.ndarray  # (7, 2)
    gripper_act: int
    finger_qpos_adr: np.ndarray  # (2,)
    finger_dof_adr: np.ndarray  # (2,)
    finger_travel: float  # per-finger slide range (m)
    gripper_tendon: int
    link7: int  # body id of the last wrist link
    ft_body: int  # body the F/T site is on (its subtree's weight is what the sensor supports at rest)
    tcp_site: int
    force_adr: int  # sensordata address of {arm}_ft_force (3)
    torque_adr: int  # sensordata address of {arm}_ft_torque (3)


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    arms: dict[str, ArmIds]
    base_body: int
    cameras: dict[str, int]  # obs key -> camera id
    image_size: tuple[int, int]  # (height, width)
    table_top_z: float = TABLE_TOP_Z


def _ids(model: mujoco.MjModel, obj: mujoco.mjtObj, names: list[str]) -> np.ndarray:
    out = []
    for n in names:
        i = mujoco.mj_name2id(model, obj, n)
        if i < 0:
            raise ValueError(f"robot model has no {obj.name[6:].lower()} named {n!r} (WORKSPACE 'The built-in robot')")
        out.append(i)
    return np.asarray(out, dtype=np.int64)


def scene_info(model: mujoco.MjModel, image_size=(96, 96)) -> SceneInfo:
    """Name -> index lookups for a compiled model that contains the built-in robot."""
    arms = {}
    for arm in ARMS:
        jids = _ids(model, mujoco.mjtObj.mjOBJ_JOINT, [f"{arm}_joint{i}" for i in range(1, NUM_ARM_JOINTS + 1)])
        fids = _ids(model, mujoco.mjtObj.mjOBJ_JOINT, [f"{arm}_finger_joint{i}" for i in (1, 2)])
        (ft_site,) = _ids(model, mujoco.mjtObj.mjOBJ_SITE, [f"{arm}_ft_site"])
        force_id, torque_id = _ids(model, mujoco.mjtObj.mjOBJ_SENSOR, [f"{arm}_ft_force", f"{arm}_ft_torque"])
        arms[arm] = ArmIds(
            joint_ids=jids,
            qpos_adr=model.jnt_qposadr[jids].copy(),
            dof_adr=model.jnt_dofadr[jids].copy(),
            act_ids=_ids(model, mujoco.mjtObj.mjOBJ_ACTUATOR, [f"{arm}_act{i}" for i in range(1, NUM_ARM_JOINTS + 1)]),
            joint_range=model.jnt_range[jids].copy(),
            gripper_act=int(_ids(model, mujoco.mjtObj.mjOBJ_ACTUATOR, [f"{arm}_gripper"])[0]),
            finger_qpos_adr=model.jnt_qposadr[fids].copy(),
            finger_dof_adr=model.jnt_dofadr[fids].copy(),
            finger_travel=float(model.jnt_range[fids[0], 1]),
            gripper_tendon=int(_ids(model, mujoco.mjtObj.mjOBJ_TENDON, [f"{arm}_gripper_tendon"])[0]),
            link7=int(_ids(model, mujoco.mjtObj.mjOBJ_BODY, [f"{arm}_link7"])[0]),
            ft_body=int(model.site_bodyid[ft_site]),
            tcp_site=int(_ids(model, mujoco.mjtObj.mjOBJ_SITE, [f"{arm}_tcp_site"])[0]),
            force_adr=int(model.sensor_adr[force_id]),
            torque_adr=int(model.sensor_adr[torque_id]),
        )
    cams = {k: int(_ids(model, mujoco.mjtObj.mjOBJ_CAMERA, [v])[0]) for k, v in CAMERAS.items()}
    (base,) = _ids(model, mujoco.mjtObj.mjOBJ_BODY, ["base"])
    return SceneInfo(arms=arms, base_body=int(base), cameras=cams, image_size=tuple(int(s) for s in image_size))


def robot_spec(robot_xml: str | Path | None = None) -> mujoco.MjSpec:
    path = Path(robot_xml) if robot_xml is not None else ROBOT_XML
    if not path.exists():
        raise FileNotFoundError(f"robot MJCF not found at {path} (the kinematics room writes amc_dual_arm.xml)")
    return mujoco.MjSpec.from_file(str(path))


def _add_world(spec: mujoco.MjSpec, image_size: tuple[int, int]) -> None:
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    h, w = image_size
    spec.visual.global_.offwidth = max(int(w), 64)
    spec.visual.global_.offheight = max(int(h), 64)
    spec.visual.quality.offsamples = 0  # no MSAA: 2.5x faster offscreen rendering on llvmpipe at 96x96
    spec.visual.headlight.ambient = [0.3, 0.3, 0.3]
    spec.visual.headlight.diffuse = [0.3, 0.3, 0.3]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.add_texture(
        name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.75, 0.8, 0.88], rgb2=[0.35, 0.38, 0.45], width=64, height=64,
    )  # fmt: skip

    wb = spec.worldbody
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3.0, 3.0, 0.05], rgba=[0.55, 0.57, 0.6, 1.0])
    cx, hx = 0.5 * (TABLE_X0 + TABLE_X1), 0.5 * (TABLE_X1 - TABLE_X0)
    table = wb.add_body(name="table", pos=[cx, 0.0, TABLE_TOP_Z - 0.5 * TABLE_THICKNESS])
    table.add_geom(
        name="table_top",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, TABLE_HALF_Y, 0.5 * TABLE_THICKNESS],
        rgba=[0.72, 0.6, 0.45, 1.0],
        friction=[1.0, 0.005, 0.0001],
    )
    leg_h = TABLE_TOP_Z - TABLE_THICKNESS
    for i, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        table.add_geom(
            name=f"table_leg{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.03, 0.03, 0.5 * leg_h],
            pos=[sx * (hx - 0.05), sy * (TABLE_HALF_Y - 0.05), -0.5 * TABLE_THICKNESS - 0.5 * leg_h],
            rgba=[0.45, 0.35, 0.25, 1.0],
            contype=0,
            conaffinity=0,
        )
    wb.add_light(name="key_light", pos=[0.4, -0.6, 2.6], dir=[0.1, 0.25, -1.0], diffuse=[0.45, 0.45, 0.45])
    wb.add_light(name="fill_light", pos=[0.9, 0.8, 2.2], dir=[-0.2, -0.3, -1.0], diffuse=[0.25, 0.25, 0.25])


def build_scene(
    task: Task | None = None,
    layout: Layout | None = None,
    *,
    image_size: tuple[int, int] = (96, 96),
    robot_xml: str | Path | None = None,
) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compile robot + floor + table + lights (+ the task's objects for `layout`); image_size is (height, width)."""
    if len(image_size) != 2 or min(image_size) < 8:
        raise ValueError(f"image_size must be (height, width) with both >= 8, got {image_size!r}")
    spec = robot_spec(robot_xml)
    _add_world(spec, image_size)
    if task is not None:
        if layout is None:
            raise ValueError("build_scene: a task needs a layout (task.sample_layout(rng, split))")
        task.add_objects(spec, layout)
    model = spec.compile()
    return model, scene_info(model, image_size)


def home_state16() -> np.ndarray:
    """The home configuration in the 16-D state layout, grippers open."""
    return LAYOUT.join({arm: (HOME_Q[arm], 1.0) for arm in ARMS})


def split_state16(x: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray | float]]:
    """{arm: (q(..., 7), g(...))} from 16-D states/actions in the SPEC layout [q_L, g_L, q_R, g_R] (g is a numpy
    float for one state, an array for a batch)."""
    return LAYOUT.split(np.asarray(x))


def join_state16(q_left, g_left, q_right, g_right) -> np.ndarray:
    return LAYOUT.join({"left": (q_left, g_left), "right": (q_right, g_right)})
