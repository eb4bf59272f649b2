"""Kinematic MJCF models for the example robot specs (`examples/robots/aloha.json`, `panda.json`, `iiwa.json`).

    python tools/example_robot_models.py --out DIR [aloha panda iiwa]     # DIR/NAME.xml, one per robot
    python -m amc_jax.labels --dataset DATA --robot examples/robots/panda.json --model DIR/panda.xml

The vendors' models (meshes, inertias) are not shipped; these are look-alikes written from the robots' public
kinematic descriptions, with exactly the joint and body names the example specs use: the published joint frames and
joint ranges, primitive geoms (FK never reads them). They are what the tests run the own-robot pipeline on. For your
real robot use its own MJCF / URDF (e.g. MuJoCo Menagerie's franka_emika_panda, aloha, kuka_iiwa_14) and put ITS joint
and body names in the spec.

  aloha_xml()   ALOHA-like bimanual: two ViperX-300-6DOF-like arms (waist z, shoulder y, elbow y, forearm roll x,
                wrist angle y, wrist rotate x; Interbotix vx300s joint offsets) mounted at x = -/+0.469 m facing each
                other (the right arm turned 180 deg about z), mirrored slide fingers; tool axis +x.
  panda_xml()   Franka-Panda-like single 7-DoF arm (Franka's published joint frames), hand at 0.107 m on link 7
                turned -45 deg about z, two slide fingers 0..0.04 m; tool axis +z.
  iiwa_xml()    KUKA-iiwa-14-like single 7-DoF arm (alternating z / y joints), no gripper.

Each body gets a small capsule so that MuJoCo compiles masses; FK never reads them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "robots"
NAMES = ("aloha", "panda", "iiwa")

_GEOM = '<geom type="capsule" size="0.02" fromto="0 0 0 0.01 0 0" mass="0.1"/>'


def _mujoco(model: str, root: str, inner: str) -> str:
    """A model document: radians (MuJoCo's default unit is degrees), one root body holding `inner`."""
    return (f'<mujoco model="{model}"><compiler angle="radian"/><worldbody><body name="{root}">{_GEOM}{inner}'
            "</body></worldbody></mujoco>")  # fmt: skip


def _viperx(prefix: str, pos: str, euler: str) -> str:
    p = prefix
    return f"""
    <body name="{p}/base_link" pos="{pos}" euler="{euler}">{_GEOM}
      <body name="{p}/shoulder_link" pos="0 0 0.079">{_GEOM}
        <joint name="{p}/waist" type="hinge" axis="0 0 1" range="-3.14 3.14"/>
        <body name="{p}/upper_arm_link" pos="0 0 0.04805">{_GEOM}
          <joint name="{p}/shoulder" type="hinge" axis="0 1 0" range="-1.85 1.26"/>
          <body name="{p}/upper_forearm_link" pos="0.05955 0 0.3">{_GEOM}
            <joint name="{p}/elbow" type="hinge" axis="0 1 0" range="-1.76 1.6"/>
            <body name="{p}/lower_forearm_link" pos="0.2 0 0">{_GEOM}
              <joint name="{p}/forearm_roll" type="hinge" axis="1 0 0" range="-3.14 3.14"/>
              <body name="{p}/wrist_link" pos="0.1 0 0">{_GEOM}
                <joint name="{p}/wrist_angle" type="hinge" axis="0 1 0" range="-1.87 2.23"/>
                <body name="{p}/gripper_link" pos="0.069744 0 0">{_GEOM}
                  <joint name="{p}/wrist_rotate" type="hinge" axis="1 0 0" range="-3.14 3.14"/>
                  <body name="{p}/left_finger_link" pos="0.0687 0 0">{_GEOM}
                    <joint name="{p}/left_finger" type="slide" axis="0 1 0" range="0.021 0.057"/>
                  </body>
                  <body name="{p}/right_finger_link" pos="0.0687 0 0">{_GEOM}
                    <joint name="{p}/right_finger" type="slide" axis="0 1 0" range="-0.057 -0.021"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def aloha_xml() -> str:
    arms = _viperx("left", "-0.469 0 0", "0 0 0") + _viperx("right", "0.469 0 0", "0 0 3.14159265358979")
    return _mujoco("aloha_like", "world_frame", arms)


# Franka Panda joint frames (parent -> child origin xyz, roll about x), joint axis z in every child frame.
PANDA_FRAMES = (
    ("0 0 0.333", 0.0),
    ("0 0 0", -1.5707963267948966),
    ("0 -0.316 0", 1.5707963267948966),
    ("0.0825 0 0", 1.5707963267948966),
    ("-0.0825 0.384 0", -1.5707963267948966),
    ("0 0 0", 1.5707963267948966),
    ("0.088 0 0", 1.5707963267948966),
)
PANDA_RANGES = ((-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698), (-2.8973, 2.8973),
                (-0.0175, 3.7525), (-2.8973, 2.8973))  # fmt: skip


def panda_xml() -> str:
    inner = f"""<body name="panda_hand" pos="0 0 0.107" euler="0 0 -0.7853981633974483">{_GEOM}
      <body name="panda_leftfinger" pos="0 0 0.0584">{_GEOM}
        <joint name="panda_finger_joint1" type="slide" axis="0 1 0" range="0 0.04"/></body>
      <body name="panda_rightfinger" pos="0 0 0.0584">{_GEOM}
        <joint name="panda_finger_joint2" type="slide" axis="0 -1 0" range="0 0.04"/></body>
    </body>"""
    for i in range(7, 0, -1):
        pos, roll = PANDA_FRAMES[i - 1]
        lo, hi = PANDA_RANGES[i - 1]
        joint = f'<joint name="panda_joint{i}" type="hinge" axis="0 0 1" range="{lo} {hi}"/>'
        inner = f'<body name="panda_link{i}" pos="{pos}" euler="{roll} 0 0">{_GEOM}{joint}{inner}</body>'
    return _mujoco("panda_like", "panda_link0", inner)


IIWA_FRAMES = (("0 0 0.1575", "0 0 1"), ("0 0 0.2025", "0 1 0"), ("0 0 0.2045", "0 0 1"), ("0 0 0.2155", "0 -1 0"),
               ("0 0 0.1845", "0 0 1"), ("0 0 0.2155", "0 1 0"), ("0 0 0.081", "0 0 1"))  # fmt: skip


def iiwa_xml() -> str:
    inner = ""
    for i in range(7, 0, -1):
        pos, axis = IIWA_FRAMES[i - 1]
        joint = f'<joint name="iiwa_joint_{i}" type="hinge" axis="{axis}" range="-2.9 2.9"/>'
        inner = f'<body name="iiwa_link_{i}" pos="{pos}">{_GEOM}{joint}{inner}</body>'
    return _mujoco("iiwa_like", "iiwa_link_0", inner)


def write_model(tmp: Path, name: str) -> Path:
    """Write one of the models ("aloha", "panda", "iiwa") to tmp/NAME.xml and return the path."""
    text = {"aloha": aloha_xml, "panda": panda_xml, "iiwa": iiwa_xml}[name]()
    path = Path(tmp) / f"{name}.xml"
    path.write_text(text)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python tools/example_robot_models.py", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="directory for NAME.xml")
    p.add_argument("names", nargs="*", metavar="NAME", help=f"robots among {', '.join(NAMES)} (default: all)")
    args = p.parse_args(argv)
    bad = [n for n in args.names if n not in NAMES]
    if bad:
        p.error(f"unknown robots {bad}; choose from {list(NAMES)}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    for name in args.names or NAMES:
        path = write_model(args.out, name)
        print(f"wrote {path} (spec: {EXAMPLES / (name + '.json')})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
