"""Articulated humanoid figures: their MuJoCo bodies and a walking gait.

A person is one MuJoCo body tree driven kinematically (no dynamics): the root has slide x, slide y and a
yaw hinge (world frame), and hips, knees, shoulders and elbows are hinges about the person's lateral axis.
The person faces +x of its root frame; a positive hinge angle swings a limb's lower end backwards (-x).

qpos layout per person (JOINTS order): x, y (metres), yaw (radians), hip_l, hip_r, knee_l, knee_r,
shoulder_l, shoulder_r, elbow_l, elbow_r (radians).
Keypoint sites (for the teacher's visibility labels): head, shoulder_l, shoulder_r, torso, hip_l, hip_r,
knee_l, knee_r; the seventh keypoint "lower body" is the knees' midpoint.
"""

from __future__ import annotations

import math

import numpy as np

from .appearance import HAT_COLOURS, SHIRT_COLOURS, SKIN_TONES, TROUSER_COLOURS, Appearance

JOINTS = ("x", "y", "yaw", "hip_l", "hip_r", "knee_l", "knee_r", "shoulder_l", "shoulder_r", "elbow_l", "elbow_r")
SITES = ("head", "shoulder_l", "shoulder_r", "torso", "hip_l", "hip_r", "knee_l", "knee_r")
NUM_KEYPOINTS = 7
PERSON_RADIUS = 0.3  # metres: footprint used for route planning and the robot's contact margin
_SITE_GROUP = 5  # hidden in renders (mjvOption shows site groups 0-2 by default)


def _rgba(rgb: tuple[float, float, float]) -> str:
    return f"{rgb[0]:.3f} {rgb[1]:.3f} {rgb[2]:.3f} 1"


def person_dims(a: Appearance) -> dict[str, float]:
    """Body measurements in metres for an appearance (proportions of an adult, scaled by height and build)."""
    h, b = a.height, {"slim": 0.85, "average": 1.0, "broad": 1.2}[a.build]
    s = h / 1.75
    return {
        "height": h,
        "width": b * s,  # lateral scale
        "hip_z": 0.49 * h,
        "thigh": 0.23 * h,
        "shin": 0.22 * h,
        "shoulder_z": 0.80 * h,
        "shoulder_y": 0.19 * b * s,
        "upper_arm": 0.17 * h,
        "forearm": 0.15 * h,
        "head_r": 0.062 * h,
        "torso_r": 0.14 * b * s,
        "half_width": 0.26 * b * s,  # shoulder half width incl. arms, for the prompt cuboid
        "half_depth": 0.2 * s,
    }


def _f(*xs: float) -> str:
    return " ".join(f"{x:.3f}" for x in xs)


def person_mjcf(index: int, a: Appearance) -> str:
    """MJCF <body> of person `index`: geoms named p{index}_*, joints p{index}_{JOINTS[k]}."""
    d = person_dims(a)
    p = f"p{index}_"
    h, w = d["height"], d["width"]
    shirt, trousers = _rgba(SHIRT_COLOURS[a.shirt]), _rgba(TROUSER_COLOURS[a.trousers])
    skin, shoes = _rgba(SKIN_TONES[a.skin]), "0.1 0.08 0.07 1"

    def geom(kind: str, rgba: str, name: str = "", **attrs: str) -> str:
        # People collide with nothing but the robot (conaffinity 2 against the robot's contype): see mjcf.py.
        named = f' name="{p}{name}"' if name else ""
        extra = "".join(f' {k}="{v}"' for k, v in attrs.items())
        return f'<geom{named} type="{kind}"{extra} rgba="{rgba}" contype="0" conaffinity="2"/>'

    def site(name: str, pos: str) -> str:
        return f'<site name="{p}site_{name}" pos="{pos}" group="{_SITE_GROUP}" size="0.02"/>'

    def hinge(name: str) -> str:
        return f'<joint name="{p}{name}" type="hinge" axis="0 1 0"/>'

    head_z = h - d["head_r"]
    hat = ""
    if a.hat:
        hc = _rgba(HAT_COLOURS[a.hat])
        hat = geom("cylinder", hc, "hat", pos=_f(0, 0, h - 0.015), size=_f(d["head_r"] * 1.08, 0.035)) + geom(
            "cylinder", hc, "brim", pos=_f(0.03, 0, h - 0.045), size=_f(d["head_r"] * 1.7, 0.006)
        )

    def arm(side: str, y: float) -> str:
        ua, fa = d["upper_arm"], d["forearm"]
        return (
            f'<body name="{p}uarm_{side}" pos="{_f(0, y, d["shoulder_z"])}">{hinge(f"shoulder_{side}")}'
            + site(f"shoulder_{side}", "0 0 -0.03")
            + geom("capsule", shirt, fromto=_f(0, 0, 0, 0, 0, -ua), size=_f(0.045 * w))
            + f'<body pos="{_f(0, 0, -ua)}">{hinge(f"elbow_{side}")}'
            + geom("capsule", skin, fromto=_f(0, 0, 0, 0, 0, -fa), size=_f(0.037 * w))
            + "</body></body>"
        )

    def leg(side: str, y: float) -> str:
        th, sh = d["thigh"], d["shin"]
        return (
            f'<body name="{p}thigh_{side}" pos="{_f(0, y, d["hip_z"])}">{hinge(f"hip_{side}")}'
            + site(f"hip_{side}", "0 0 0")
            + geom("capsule", trousers, fromto=_f(0, 0, 0, 0, 0, -th), size=_f(0.068 * w))
            + f'<body pos="{_f(0, 0, -th)}">{hinge(f"knee_{side}")}'
            + site(f"knee_{side}", "0 0 0")
            + geom("capsule", trousers, fromto=_f(0, 0, 0, 0, 0, -sh), size=_f(0.052 * w))
            + geom("box", shoes, pos=_f(0.05, 0, -sh - 0.02), size=_f(0.11 * h / 1.75, 0.045, 0.03))
            + "</body></body>"
        )

    tz0, tz1 = 0.55 * h, 0.80 * h - d["torso_r"] * 0.6
    sy = d["shoulder_y"]
    return (
        f'<body name="{p}root">'
        f'<joint name="{p}x" type="slide" axis="1 0 0"/><joint name="{p}y" type="slide" axis="0 1 0"/>'
        f'<joint name="{p}yaw" type="hinge" axis="0 0 1"/>'
        + site("head", _f(0, 0, head_z))
        + site("torso", _f(0, 0, 0.65 * h))
        + geom("capsule", trousers, "pelvis", fromto=_f(0, -0.09 * w, 0.5 * h, 0, 0.09 * w, 0.5 * h), size=_f(0.1 * w))
        + geom("capsule", shirt, "torso", fromto=_f(0, 0, tz0, 0, 0, tz1), size=_f(d["torso_r"]))
        + geom("capsule", shirt, "shoulders", fromto=_f(0, -sy, 0.795 * h, 0, sy, 0.795 * h), size=_f(0.05 * w))
        + geom("capsule", skin, "neck", fromto=_f(0, 0, 0.8 * h, 0, 0, head_z - d["head_r"] * 0.5), size=_f(0.04 * w))
        + geom("sphere", skin, "head", pos=_f(0, 0, head_z), size=_f(d["head_r"]))
        + hat
        + arm("l", sy + 0.02)
        + arm("r", -sy - 0.02)
        + leg("l", 0.09 * w)
        + leg("r", -0.09 * w)
        + "</body>"
    )


def gait_angles(phase: float, amplitude: float) -> np.ndarray:
    """Limb angles [8] (JOINTS[3:] order, radians) at gait `phase` (radians) and amplitude in [0, 1].

    Legs swing opposite to each other and to the arms; a knee flexes while its leg swings forward
    (hip angle decreasing), which is when cos(phase) > 0 for the left leg.
    """
    a = 0.45 * amplitude
    s, c = math.sin(phase), math.cos(phase)
    return np.array(
        [
            -a * s,  # hip_l (negative = thigh forward)
            a * s,  # hip_r
            0.9 * amplitude * max(0.0, c),  # knee_l (positive = shin back)
            0.9 * amplitude * max(0.0, -c),  # knee_r
            0.7 * a * s,  # shoulder_l swings with the right leg
            -0.7 * a * s,  # shoulder_r
            -0.25 - 0.2 * amplitude,  # elbow_l (negative = forearm forward)
            -0.25 - 0.2 * amplitude,  # elbow_r
        ]
    )


def stride_length(height: float) -> float:
    """Metres walked per full gait cycle (two steps) for a person of `height` metres."""
    return 1.45 * height / 1.75
