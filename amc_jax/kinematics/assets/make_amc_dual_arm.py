"""Generator for `amc_dual_arm.xml`, the built-in dual 7-DoF robot (WORKSPACE "The built-in robot").

Run `python amc_jax/kinematics/assets/make_amc_dual_arm.py` to rewrite the XML next to this file.
The XML is committed; this script documents how it was made and keeps the two arms identical.

Kinematics: each arm follows the Franka Emika Panda's published modified-DH parameters
(a, d, alpha per joint; flange 0.107 m along link7 z) and joint limits. Bodies carry the
DH transform as `pos` + `quat`, each joint rotates about its body's local z. Geometry is
primitive (capsules and boxes for collision, a few contype=0 cylinders for looks), so every
collision pair is one that MJX implements.

Hand: link7 -> `{arm}_ft_link` (F/T sensor disc, site `{arm}_ft_site`) -> `{arm}_hand` (rotated
-45 deg about z as on the Panda) -> two slide fingers. The fingertip pad centre sits 0.200 m along
link7's z at any opening, which is the TCP (SPEC section 1).

Collision bitmask: robot geoms have contype=1, conaffinity=2, so they never collide with each
other (no self collision, no arm-arm collision) but do collide with scene geoms left at the
MuJoCo default contype=conaffinity=1.
"""

from __future__ import annotations

import math
from pathlib import Path

# Panda modified DH (Craig): frame i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(q_i) TransZ(d_i).
# (a_{i-1}, d_i, alpha_{i-1}) for joints 1..7.
PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
PANDA_FLANGE = 0.107
PANDA_LIMITS = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)
# Link masses after the Panda's published inertial estimates (kg).
PANDA_MASS = (4.97, 0.646, 3.229, 3.588, 1.226, 1.667, 0.736)
KP = (4500, 4500, 3500, 3500, 2000, 2000, 2000)
# About critical damping for the joint-space inertia near the ready pose (max over nearby poses:
# 2 sqrt(kp M_ii) = 175 215 133 112 33 33 29). More damping would be explicit when the force limit clamps
# the actuator (dt kv / M_ii > 2 on the wrist joints) and the joint chatters at the limit.
KV = (150, 200, 100, 100, 30, 30, 25)
FORCE = (87, 87, 87, 87, 12, 12, 12)

MOUNT_X, MOUNT_Y, MOUNT_Z = 0.12, 0.25, 0.78
FT_OFFSET = 0.012  # sensor disc thickness between flange and hand
FINGER_BASE = 0.05  # finger body origin along hand z
PAD_CENTRE = 0.031  # pad centre along finger z: 0.107 + 0.012 + 0.05 + 0.031 = 0.200
FINGER_TRAVEL = 0.04  # per finger; max opening 8 cm

# Capsules per link in the link's own frame: (fromto, radius). Chosen so the chain looks like an
# arm and keeps the segment between consecutive joint origins covered.
LINK_GEOMS = {
    1: (((0, 0, -0.19), (0, 0, -0.03), 0.06),),
    2: (((0, 0, -0.05), (0, 0, 0.05), 0.06), ((0, -0.04, 0), (0, -0.2, 0), 0.055)),
    3: (((0, 0, -0.11), (0, 0, -0.03), 0.055), ((0.0, 0, 0), (0.0825, 0, 0), 0.05)),
    4: (((0, 0, -0.05), (0, 0, 0.05), 0.055), ((0, 0, 0), (-0.0825, 0.06, 0), 0.05)),
    5: (((0, 0, -0.31), (0, 0, -0.06), 0.05),),
    6: (((0, 0, -0.04), (0, 0, 0.04), 0.05), ((0, 0, 0), (0.088, 0, 0), 0.045)),
    7: (((0, 0, -0.03), (0, 0, 0.085), 0.045),),
}


def _quat_x(angle: float) -> str:
    c, s = math.cos(angle / 2), math.sin(angle / 2)
    return _fmt((c, s, 0.0, 0.0))


def _fmt(v) -> str:
    return " ".join(f"{x:.9g}" if abs(x) > 1e-12 else "0" for x in v)


def _arm(arm: str, y: float, indent: str) -> str:
    out = []
    ind = indent
    out.append(f'{ind}<body name="{arm}_link0" pos="{_fmt((MOUNT_X, y, MOUNT_Z))}">')
    out.append(
        f'{ind}  <geom name="{arm}_link0_geom" class="robot" type="capsule" fromto="0 0 0.02 0 0 0.14" size="0.07"'
        ' mass="0.63"/>'
    )
    depth = 1
    for i, ((a, d, alpha), (lo, hi), mass) in enumerate(zip(PANDA_DH, PANDA_LIMITS, PANDA_MASS), start=1):
        ind = indent + "  " * depth
        pos = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        quat = f' quat="{_quat_x(alpha)}"' if alpha != 0.0 else ""
        out.append(f'{ind}<body name="{arm}_link{i}" pos="{_fmt(pos)}"{quat} gravcomp="1">')
        out.append(f'{ind}  <joint name="{arm}_joint{i}" class="arm" range="{lo} {hi}"/>')
        geoms = LINK_GEOMS[i]
        share = mass / len(geoms)
        for k, (p0, p1, r) in enumerate(geoms):
            out.append(
                f'{ind}  <geom name="{arm}_link{i}_geom{k}" class="robot" type="capsule" '
                f'fromto="{_fmt(p0 + p1)}" size="{r}" mass="{share:.4g}"/>'
            )
        depth += 1
    ind = indent + "  " * depth
    # F/T body: the sensor measures the wrench its parent (link7) exerts on hand + fingers + disc.
    out.append(f'{ind}<body name="{arm}_ft_link" pos="0 0 {PANDA_FLANGE}" gravcomp="1">')
    out.append(
        f'{ind}  <geom name="{arm}_ft_geom" class="visual" type="cylinder" size="0.045 {FT_OFFSET / 2}"'
        f' pos="0 0 {FT_OFFSET / 2}" rgba="0.2 0.2 0.2 1"/>'
    )
    out.append(f'{ind}  <inertial pos="0 0 {FT_OFFSET / 2}" mass="0.1" diaginertia="6e-5 6e-5 1e-4"/>')
    out.append(f'{ind}  <site name="{arm}_ft_site" pos="0 0 0" size="0.01" group="4" rgba="1 0 0 1"/>')
    hq = _fmt((math.cos(-math.pi / 8), 0.0, 0.0, math.sin(-math.pi / 8)))
    ind2 = ind + "  "
    out.append(f'{ind2}<body name="{arm}_hand" pos="0 0 {FT_OFFSET}" quat="{hq}" gravcomp="1">')
    out.append(
        f'{ind2}  <geom name="{arm}_hand_geom" class="robot" type="box" size="0.025 0.085 0.025"'
        ' pos="0 0 0.025" mass="0.73" rgba="0.9 0.9 0.9 1"/>'
    )
    # Camera looks along the hand's +z (camera frame looks along its own -z), from beside the palm.
    out.append(f'{ind2}  <camera name="{arm}_wrist_cam" pos="0.06 0 0.02" quat="0 1 0 0" fovy="75"/>')
    out.append(
        f'{ind2}  <site name="{arm}_tcp_site" pos="0 0 {FINGER_BASE + PAD_CENTRE}" size="0.005" group="4"'
        ' rgba="0 1 0 1"/>'
    )
    for k, sgn in ((1, 1), (2, -1)):
        ind3 = ind2 + "  "
        out.append(f'{ind3}<body name="{arm}_finger{k}" pos="0 0 {FINGER_BASE}" gravcomp="1">')
        out.append(f'{ind3}  <joint name="{arm}_finger_joint{k}" class="finger" axis="0 {sgn} 0"/>')
        out.append(
            f'{ind3}  <geom name="{arm}_finger{k}_geom" class="robot" type="box" size="0.01 0.006 0.025"'
            f' pos="0 {sgn * 0.015:.4g} 0.025" mass="0.015" rgba="0.3 0.3 0.3 1"/>'
        )
        out.append(
            f'{ind3}  <geom name="{arm}_pad{k}" class="pad" type="box" size="0.009 0.0045 0.016"'
            f' pos="0 {sgn * 0.0045:.4g} {PAD_CENTRE}" mass="0.005"/>'
        )
        out.append(f"{ind3}</body>")
    out.append(f"{ind2}</body>")
    out.append(f"{ind}</body>")
    for depth_back in range(depth - 1, -1, -1):
        out.append(indent + "  " * depth_back + "</body>")
    return "\n".join(out)


def _cam_xyaxes(pos, target) -> str:
    # MuJoCo cameras look along their local -z; x is image right, y is image up.
    d = [t - p for t, p in zip(target, pos)]
    n = math.sqrt(sum(c * c for c in d))
    d = [c / n for c in d]
    x = (d[1], -d[0], 0.0)  # horizontal, to the right of the viewing direction
    nx = math.sqrt(sum(c * c for c in x))
    x = tuple(c / nx for c in x)
    z = tuple(-c for c in d)
    y = (z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0])
    return _fmt(x + y)


def make_xml() -> str:
    cam_pos = (-0.25, 0.0, 2.0)
    cam_xy = _cam_xyaxes(cam_pos, (0.6, 0.0, 0.75))
    actuators = []
    for arm in ("right", "left"):
        for i in range(1, 8):
            actuators.append(
                f'    <position name="{arm}_act{i}" joint="{arm}_joint{i}" kp="{KP[i - 1]}" kv="{KV[i - 1]}"'
                f' ctrlrange="{PANDA_LIMITS[i - 1][0]} {PANDA_LIMITS[i - 1][1]}"'
                f' forcerange="-{FORCE[i - 1]} {FORCE[i - 1]}"/>'
            )
        # ctrl in [0, 1] (1 = open) -> tendon length (q1 + q2) / (2 * travel) in [0, 1].
        actuators.append(
            f'    <position name="{arm}_gripper" tendon="{arm}_gripper_tendon" kp="10"'
            ' ctrlrange="0 1" forcerange="-3 3"/>'
        )
    tendons = []
    equalities = []
    sensors = []
    coef = 1.0 / (2 * FINGER_TRAVEL)
    for arm in ("right", "left"):
        tendons.append(
            f'    <fixed name="{arm}_gripper_tendon">\n'
            f'      <joint joint="{arm}_finger_joint1" coef="{coef:.6g}"/>\n'
            f'      <joint joint="{arm}_finger_joint2" coef="{coef:.6g}"/>\n'
            "    </fixed>"
        )
        equalities.append(
            f'    <joint name="{arm}_finger_coupling" joint1="{arm}_finger_joint1" joint2="{arm}_finger_joint2"'
            ' polycoef="0 1 0 0 0" solref="0.005 1"/>'
        )
        sensors.append(f'    <force name="{arm}_ft_force" site="{arm}_ft_site"/>')
        sensors.append(f'    <torque name="{arm}_ft_torque" site="{arm}_ft_site"/>')
    body = "\n".join(
        [
            '    <body name="base" pos="0 0 0">',
            '      <geom name="torso" class="robot" type="box" size="0.1 0.17 0.45" pos="-0.05 0 0.45"'
            ' mass="30" rgba="0.35 0.38 0.42 1"/>',
            '      <geom name="head" class="visual" type="sphere" size="0.09" pos="-0.05 0 1.0"'
            ' rgba="0.35 0.38 0.42 1"/>',
            f'      <geom name="right_shelf" class="robot" type="box" size="0.1 0.08 0.02"'
            f' pos="{_fmt((MOUNT_X - 0.04, -MOUNT_Y, MOUNT_Z - 0.02))}" mass="2"/>',
            f'      <geom name="left_shelf" class="robot" type="box" size="0.1 0.08 0.02"'
            f' pos="{_fmt((MOUNT_X - 0.04, MOUNT_Y, MOUNT_Z - 0.02))}" mass="2"/>',
            f'      <camera name="base_cam" pos="{_fmt(cam_pos)}" xyaxes="{cam_xy}" fovy="60"/>',
            _arm("right", -MOUNT_Y, "      "),
            _arm("left", MOUNT_Y, "      "),
            "    </body>",
        ]
    )
    return f"""<!-- Generated by make_amc_dual_arm.py; edit the generator, not this file. -->
<mujoco model="amc_dual_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <default class="arm">
      <joint axis="0 0 1" damping="1.0" armature="0.1" frictionloss="0"/>
    </default>
    <default class="finger">
      <joint type="slide" range="0 {FINGER_TRAVEL}" damping="20" armature="0.1"/>
    </default>
    <default class="robot">
      <geom contype="1" conaffinity="2" condim="3" friction="1 0.005 0.0001" rgba="0.85 0.85 0.88 1"/>
    </default>
    <default class="pad">
      <geom contype="1" conaffinity="2" condim="4" friction="1.5 0.01 0.001" solref="0.004 1"
            solimp="0.95 0.99 0.001" priority="1" rgba="0.15 0.15 0.15 1"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="2"/>
    </default>
  </default>
  <worldbody>
{body}
  </worldbody>
  <tendon>
{chr(10).join(tendons)}
  </tendon>
  <equality>
{chr(10).join(equalities)}
  </equality>
  <actuator>
{chr(10).join(actuators)}
  </actuator>
  <sensor>
{chr(10).join(sensors)}
  </sensor>
</mujoco>
"""


if __name__ == "__main__":
    out = Path(__file__).with_name("amc_dual_arm.xml")
    out.write_text(make_xml())
    print(f"wrote {out}")
