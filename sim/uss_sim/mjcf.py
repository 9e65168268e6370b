"""MuJoCo XML for one episode: the scene, its people and the tracker robot with its camera rig.

Contacts are filtered by bit masks so that MuJoCo computes only the pairs we use:
  walls and obstacles  contype 0, conaffinity 1
  people               contype 0, conaffinity 2
  robot                contype 3, conaffinity 3   (touches walls, obstacles and people; nothing else does)
The floor takes no part in collisions. Shadows and multisampling are off: on Mesa's software rasteriser
they double the cost of a render (REFERENCE.md section 9). Coarse tessellation of capsules and spheres
and small textures halve it again (measured: 10 -> 2.6 ms per 128 px view on one core); at the model's input
sizes neither shows. Clip planes are scaled by the statistic extent
(10): near 0.05 m, far 60 m.
"""

from __future__ import annotations

from .appearance import Appearance
from .geometry import CameraRig
from .humanoid import person_mjcf
from .scene import WALL_HEIGHT, Box, Cylinder, SceneLayout

ROBOT_RADIUS = 0.25  # metres, the base's footprint
ROBOT_BODY = "robot"
ROBOT_GEOM = "robot_base"
STATIC = 'contype="0" conaffinity="1"'  # walls and obstacles: touched by the robot only


def _v(*xs: float) -> str:
    return " ".join(f"{x:.4f}" for x in xs)


def robot_mjcf(rig: CameraRig) -> str:
    cams = []
    for i in range(rig.views):
        x_ax, y_ax = rig.mujoco_xyaxes(i)
        pos, axes = _v(*rig.t_robot_cam[i]), _v(*x_ax, *y_ax)
        cams.append(f'<camera name="view{i}" pos="{pos}" xyaxes="{axes}" fovy="{rig.fovy_deg:.4f}"/>')
    # Base from 0.05 to 0.65 m; a thin mast up to 1.1 m stays out of the cameras' view (45 deg down at most).
    return (
        f'<body name="{ROBOT_BODY}">'
        '<joint name="robot_x" type="slide" axis="1 0 0"/><joint name="robot_y" type="slide" axis="0 1 0"/>'
        '<joint name="robot_yaw" type="hinge" axis="0 0 1"/>'
        f'<geom name="{ROBOT_GEOM}" type="cylinder" pos="0 0 0.35" size="{ROBOT_RADIUS} 0.3" rgba="0.25 0.25 0.3 1" '
        'contype="3" conaffinity="3"/>'
        '<geom type="cylinder" pos="0 0 0.88" size="0.025 0.22" rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>'
        + "".join(cams)
        + "</body>"
    )


def scene_mjcf(scene: SceneLayout, people: list[Appearance], rig: CameraRig) -> str:
    """The full MJCF document of an episode."""
    (f1, f2), w = scene.floor_rgb, scene.wall_rgb
    amb, hd = scene.ambient, scene.headlight
    statics = []
    for k, b in enumerate(scene.walls):
        pos, size = _v(b.cx, b.cy, b.height / 2), _v(b.hx, b.hy, b.height / 2)
        statics.append(f'<geom name="wall{k}" type="box" pos="{pos}" size="{size}" {STATIC} material="wall"/>')
    for k, o in enumerate(scene.obstacles):
        rgba = f"{_v(*o.rgb)} 1"
        if isinstance(o, Box):
            pos, size = _v(o.cx, o.cy, o.height / 2), _v(o.hx, o.hy, o.height / 2)
            euler = f"0 0 {o.yaw:.4f}"  # radians (compiler angle="radian")
            attrs = f'pos="{pos}" size="{size}" euler="{euler}" rgba="{rgba}"'
            statics.append(f'<geom name="obst{k}" type="box" {attrs} {STATIC}/>')
        elif isinstance(o, Cylinder):
            pos, size = _v(o.cx, o.cy, o.height / 2), _v(o.radius, o.height / 2)
            statics.append(f'<geom name="obst{k}" type="cylinder" pos="{pos}" size="{size}" rgba="{rgba}" {STATIC}/>')
    lights = "".join(
        f'<light pos="{_v(*li.pos)}" dir="0 0 -1" diffuse="{_v(li.diffuse, li.diffuse, li.diffuse)}" '
        f'directional="{"true" if li.directional else "false"}" castshadow="false" attenuation="1 0.02 0"/>'
        for li in scene.lights
    )
    bodies = "".join(person_mjcf(i, a) for i, a in enumerate(people))
    return f"""<mujoco model="uss_sim_{scene.seed}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.025"/>
  <statistic extent="10" center="{_v(scene.width / 2, scene.depth / 2, 1)}"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="10" numstacks="5" numquads="1"/>
    <global offwidth="{rig.image_size * 2 * rig.views}" offheight="{rig.image_size}"/>
    <headlight ambient="{_v(amb, amb, amb)}" diffuse="{_v(hd, hd, hd)}" specular="0 0 0"/>
    <map znear="0.005" zfar="6"/>
  </visual>
  <asset>
    <texture name="floor" type="2d" builtin="{scene.floor_builtin}" rgb1="{_v(*f1)}" rgb2="{_v(*f2)}"
      width="32" height="32" mark="random" random="0.02" markrgb="{_v(*f2)}"/>
    <material name="floor" texture="floor" texrepeat="{_v(scene.floor_repeat, scene.floor_repeat)}" texuniform="true"/>
    <texture name="wall" type="2d" builtin="flat" rgb1="{_v(*w)}" width="16" height="16" mark="random" random="0.04"
      markrgb="{_v(*(0.85 * c for c in w))}"/>
    <material name="wall" texture="wall" texrepeat="2 2" texuniform="true"/>
  </asset>
  <worldbody>
    {lights}
    <geom name="floor" type="plane" pos="{_v(scene.width / 2, scene.depth / 2, 0)}"
      size="{_v(scene.width / 2 + 1, scene.depth / 2 + 1, 0.1)}" material="floor" contype="0" conaffinity="0"/>
    <geom name="ceiling" type="box" pos="{_v(scene.width / 2, scene.depth / 2, WALL_HEIGHT + 0.05)}"
      size="{_v(scene.width / 2 + 0.5, scene.depth / 2 + 0.5, 0.05)}" rgba="0.88 0.88 0.86 1"
      contype="0" conaffinity="0"/>
    {"".join(statics)}
    {robot_mjcf(rig)}
    {bodies}
  </worldbody>
</mujoco>
"""
