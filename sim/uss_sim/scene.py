"""Seeded indoor scenes: rooms and corridors with walls, doorways, obstacles, textured floors and lights.

A scene is plain data (`SceneLayout`); `mjcf.py` turns it into MuJoCo XML and `navgrid.py` into free space.
World frame: +x east, +y north, +z up, metres; the scene spans [0, width] x [0, depth].

Layouts (drawn from the seed):
  hall      one open room with furniture and pillars;
  rooms     the floor split into two or three rooms by interior walls with doorways;
  corridor  a corridor along the long side with rooms on one or both sides, joined by doorways.
Doorways are 1.4-2.0 m wide so that a person and the robot (0.25 m radius) pass; obstacles that would cut
the walkable space in two are rejected.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .navgrid import NavGrid

WALL_HEIGHT = 2.6  # metres
WALL_THICKNESS = 0.12  # metres
PERSON_CLEARANCE = 0.35  # metres: a walker's radius plus a margin, used to check the scene stays connected


@dataclass(frozen=True)
class Box:
    """An upright box: centre (cx, cy) and half sizes (hx, hy) in metres, `height` metres, yaw radians."""

    cx: float
    cy: float
    hx: float
    hy: float
    height: float
    kind: str  # "wall", "table", "cabinet", "crate"
    rgb: tuple[float, float, float]
    yaw: float = 0.0


@dataclass(frozen=True)
class Cylinder:
    """An upright cylinder (pillar, plant pot): centre, radius and height in metres."""

    cx: float
    cy: float
    radius: float
    height: float
    kind: str
    rgb: tuple[float, float, float]


@dataclass(frozen=True)
class Light:
    pos: tuple[float, float, float]  # metres
    diffuse: float  # 0..1 grey level
    directional: bool


@dataclass
class SceneLayout:
    seed: int
    kind: str  # "hall", "rooms", "corridor"
    width: float  # metres along +x
    depth: float  # metres along +y
    walls: list[Box] = field(default_factory=list)
    obstacles: list[Box | Cylinder] = field(default_factory=list)
    floor_rgb: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.5, 0.5, 0.5), (0.4, 0.4, 0.4))
    floor_builtin: str = "checker"  # MuJoCo builtin texture: "checker" or "gradient"
    floor_repeat: float = 1.0  # texture tiles per metre
    wall_rgb: tuple[float, float, float] = (0.8, 0.8, 0.8)
    ambient: float = 0.3  # grey level of the headlight's ambient term
    headlight: float = 0.4  # grey level of the headlight's diffuse term
    lights: list[Light] = field(default_factory=list)
    nav: NavGrid | None = None


_FLOOR_PALETTE = [
    ((0.55, 0.45, 0.35), (0.45, 0.36, 0.27)),  # wood-like
    ((0.6, 0.6, 0.6), (0.4, 0.4, 0.42)),  # grey tiles
    ((0.7, 0.68, 0.62), (0.55, 0.52, 0.48)),  # beige stone
    ((0.35, 0.4, 0.45), (0.28, 0.32, 0.36)),  # blue-grey carpet
    ((0.5, 0.3, 0.25), (0.42, 0.25, 0.2)),  # terracotta
]
_WALL_PALETTE = [(0.85, 0.84, 0.8), (0.75, 0.8, 0.85), (0.85, 0.8, 0.7), (0.7, 0.75, 0.7), (0.9, 0.9, 0.9)]
_FURNITURE_PALETTE = [(0.45, 0.3, 0.2), (0.3, 0.3, 0.32), (0.6, 0.55, 0.5), (0.2, 0.35, 0.3), (0.55, 0.2, 0.15)]


def generate_scene(seed: int) -> SceneLayout:
    """Build the scene for `seed`: the same seed always gives the same layout, textures and lights."""
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    rng = np.random.default_rng([int(seed), 0x5CE])
    kind = str(rng.choice(["hall", "rooms", "corridor"], p=[0.3, 0.35, 0.35]))
    width = float(rng.uniform(12.0, 18.0))
    depth = float(rng.uniform(9.0, 13.0))
    fi = int(rng.integers(len(_FLOOR_PALETTE)))
    scene = SceneLayout(
        seed=int(seed),
        kind=kind,
        width=width,
        depth=depth,
        floor_rgb=_FLOOR_PALETTE[fi],
        floor_builtin=str(rng.choice(["checker", "gradient"], p=[0.7, 0.3])),
        floor_repeat=float(rng.uniform(0.6, 2.0)),
        wall_rgb=tuple(
            np.clip(np.array(_WALL_PALETTE[int(rng.integers(len(_WALL_PALETTE)))]) + rng.uniform(-0.05, 0.05, 3), 0, 1)
        ),
        ambient=float(rng.uniform(0.25, 0.45)),
        headlight=float(rng.uniform(0.3, 0.55)),
    )
    _outer_walls(scene)
    if kind == "rooms":
        _split_rooms(scene, rng)
    elif kind == "corridor":
        _corridor(scene, rng)
    _lights(scene, rng)
    scene.nav = _navgrid(scene)
    _furnish(scene, rng)
    return scene


def _wall(scene: SceneLayout, x0: float, y0: float, x1: float, y1: float) -> None:
    """An axis-aligned wall segment from (x0, y0) to (x1, y1)."""
    t = WALL_THICKNESS / 2
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    hx, hy = max(abs(x1 - x0) / 2, t), max(abs(y1 - y0) / 2, t)
    scene.walls.append(Box(cx, cy, hx, hy, WALL_HEIGHT, "wall", scene.wall_rgb))


def _outer_walls(scene: SceneLayout) -> None:
    w, d = scene.width, scene.depth
    _wall(scene, 0, 0, w, 0)
    _wall(scene, 0, d, w, d)
    _wall(scene, 0, 0, 0, d)
    _wall(scene, w, 0, w, d)


def _wall_with_doors(
    scene: SceneLayout, rng: np.random.Generator, axis: str, at: float, lo: float, hi: float, doors: int
) -> None:
    """A wall across the scene at x = at (axis "x") or y = at (axis "y"), from lo to hi, with door gaps."""
    span = hi - lo
    widths = rng.uniform(1.4, 2.0, doors)
    # Evenly spread door centres with jitter, kept 0.4 m from the ends.
    centres = np.sort([lo + span * (k + 0.5) / doors + rng.uniform(-0.15, 0.15) * span / doors for k in range(doors)])
    edges = [lo]
    for c, wdt in zip(centres, widths, strict=True):
        c = float(np.clip(c, lo + wdt / 2 + 0.4, hi - wdt / 2 - 0.4))
        edges += [c - wdt / 2, c + wdt / 2]
    edges.append(hi)
    for a, b in zip(edges[0::2], edges[1::2], strict=True):
        if b - a > 0.05:
            if axis == "x":
                _wall(scene, at, a, at, b)
            else:
                _wall(scene, a, at, b, at)


def _split_rooms(scene: SceneLayout, rng: np.random.Generator) -> None:
    n = int(rng.integers(2, 4))
    xs = np.sort(rng.uniform(0.25, 0.75, n - 1)) * scene.width if n > 2 else [scene.width * rng.uniform(0.4, 0.6)]
    for x in xs:
        _wall_with_doors(scene, rng, "x", float(x), 0.0, scene.depth, int(rng.integers(1, 3)))


def _corridor(scene: SceneLayout, rng: np.random.Generator) -> None:
    cw = float(rng.uniform(2.0, 2.8))  # corridor width, metres
    both = bool(rng.random() < 0.5)
    if both:
        y0 = scene.depth / 2 - cw / 2 + float(rng.uniform(-1.0, 1.0))
        lines = [y0, y0 + cw]
    else:
        lines = [scene.depth - cw] if rng.random() < 0.5 else [cw]
    for y in lines:
        _wall_with_doors(scene, rng, "y", y, 0.0, scene.width, int(rng.integers(2, 4)))
    # A cross wall splits the side rooms so that the corridor has several doors to different rooms.
    if rng.random() < 0.6:
        x = scene.width * float(rng.uniform(0.35, 0.65))
        if both:
            _wall(scene, x, 0.0, x, lines[0])
            _wall(scene, x, lines[1], x, scene.depth)
        elif lines[0] > scene.depth / 2:
            _wall(scene, x, 0.0, x, lines[0])
        else:
            _wall(scene, x, lines[0], x, scene.depth)


def _lights(scene: SceneLayout, rng: np.random.Generator) -> None:
    n = int(rng.integers(1, 4))
    for _ in range(n):
        pos = (
            float(rng.uniform(1, scene.width - 1)),
            float(rng.uniform(1, scene.depth - 1)),
            float(rng.uniform(2.4, 4.0)),
        )
        scene.lights.append(
            Light(pos=pos, diffuse=float(rng.uniform(0.4, 0.9)) / n**0.5, directional=bool(rng.random() < 0.3))
        )


def _navgrid(scene: SceneLayout) -> NavGrid:
    nav = NavGrid(scene.width, scene.depth, 0.1)
    for b in scene.walls + [o for o in scene.obstacles if isinstance(o, Box)]:
        nav.block_box(b.cx, b.cy, b.hx, b.hy, b.yaw)
    for c in scene.obstacles:
        if isinstance(c, Cylinder):
            nav.block_disc(c.cx, c.cy, c.radius)
    nav.finish()
    return nav


def _furnish(scene: SceneLayout, rng: np.random.Generator) -> None:
    """Place obstacles where they leave 0.9 m to everything else and keep the walkable space connected."""
    target = int(rng.integers(4, 10))
    _, base_regions = scene.nav.connected(PERSON_CLEARANCE)
    for _ in range(target * 6):
        if len(scene.obstacles) >= target:
            break
        kind = str(rng.choice(["table", "cabinet", "crate", "pillar", "plant"], p=[0.3, 0.2, 0.2, 0.2, 0.1]))
        rgb = tuple(
            np.clip(
                np.array(_FURNITURE_PALETTE[int(rng.integers(len(_FURNITURE_PALETTE)))]) + rng.uniform(-0.06, 0.06, 3),
                0,
                1,
            )
        )
        if kind == "pillar":
            ob: Box | Cylinder = Cylinder(0, 0, float(rng.uniform(0.18, 0.32)), WALL_HEIGHT, kind, (0.75, 0.75, 0.72))
            extent = ob.radius
        elif kind == "plant":
            ob = Cylinder(0, 0, float(rng.uniform(0.2, 0.3)), float(rng.uniform(0.8, 1.4)), kind, (0.2, 0.45, 0.2))
            extent = ob.radius
        else:
            hx, hy, h = {
                "table": (rng.uniform(0.35, 0.7), rng.uniform(0.3, 0.5), 0.75),
                "cabinet": (rng.uniform(0.25, 0.5), rng.uniform(0.2, 0.3), rng.uniform(1.6, 2.0)),
                "crate": (rng.uniform(0.25, 0.45), rng.uniform(0.25, 0.45), rng.uniform(0.5, 1.1)),
            }[kind]
            ob = Box(0, 0, float(hx), float(hy), float(h), kind, rgb, yaw=float(rng.uniform(0, np.pi)))
            extent = float(np.hypot(hx, hy))
        try:
            p = scene.nav.sample_free(rng, extent + 0.9, tries=50)
        except RuntimeError:
            continue
        ob = type(ob)(**{**ob.__dict__, "cx": float(p[0]), "cy": float(p[1])})
        trial = SceneLayout(**{**scene.__dict__, "obstacles": scene.obstacles + [ob]})
        nav = _navgrid(trial)
        _, regions = nav.connected(PERSON_CLEARANCE)
        if regions <= base_regions:
            scene.obstacles.append(ob)
            scene.nav = nav
