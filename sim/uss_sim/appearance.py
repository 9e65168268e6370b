"""Visible attributes of the simulated people and the text instructions that describe them.

An `Appearance` is what a text prompt can name: shirt and trouser colour, height class, build and hat.
`describe` writes a describing instruction (DT, STT); `GENERIC_INSTRUCTIONS` are the ten EVT-Bench-style
generic ones used by the AT split, where a twin makes any description ambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Named colours (linear-ish RGB in [0, 1]); names are what the instruction says.
SHIRT_COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.8, 0.1, 0.1),
    "blue": (0.12, 0.25, 0.8),
    "green": (0.1, 0.6, 0.2),
    "yellow": (0.9, 0.8, 0.1),
    "white": (0.92, 0.92, 0.92),
    "black": (0.08, 0.08, 0.08),
    "orange": (0.95, 0.5, 0.08),
    "purple": (0.5, 0.15, 0.6),
    "pink": (0.95, 0.5, 0.7),
    "grey": (0.5, 0.5, 0.5),
}
TROUSER_COLOURS: dict[str, tuple[float, float, float]] = {
    "black": (0.07, 0.07, 0.08),
    "blue": (0.12, 0.18, 0.45),
    "grey": (0.45, 0.45, 0.47),
    "brown": (0.4, 0.26, 0.13),
    "beige": (0.78, 0.7, 0.52),
    "white": (0.9, 0.9, 0.88),
}
HAT_COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.75, 0.1, 0.1),
    "black": (0.06, 0.06, 0.06),
    "white": (0.93, 0.93, 0.93),
    "blue": (0.1, 0.2, 0.7),
    "yellow": (0.9, 0.75, 0.1),
}
SKIN_TONES = [(0.96, 0.8, 0.69), (0.87, 0.67, 0.52), (0.72, 0.52, 0.38), (0.5, 0.34, 0.24), (0.33, 0.22, 0.15)]
HEIGHTS = {"short": (1.52, 1.62), "average": (1.66, 1.78), "tall": (1.84, 1.95)}  # metres
BUILDS = {"slim": 0.85, "average": 1.0, "broad": 1.2}  # width scale of torso and limbs

GENERIC_INSTRUCTIONS = (
    "Follow the first person in your line of sight.",
    "Follow the person in front of you.",
    "Track the person you see first.",
    "Keep following the nearest person ahead.",
    "Follow that person.",
    "Go after the person in view.",
    "Stay behind the person you are facing.",
    "Follow the pedestrian ahead of you.",
    "Track the person walking in front.",
    "Keep up with the person you can see.",
)


@dataclass(frozen=True)
class Appearance:
    shirt: str
    trousers: str
    height_class: str  # "short", "average", "tall"
    height: float  # metres, top of the head (without hat)
    build: str  # "slim", "average", "broad"
    hat: str | None  # hat colour name, or None
    skin: int  # index into SKIN_TONES

    @property
    def key(self) -> tuple:
        """What a describing instruction can tell apart (the twin of AT shares all of it)."""
        return (self.shirt, self.trousers, self.height_class, self.build, self.hat)


def random_appearance(
    rng: np.random.Generator, shirt: str | None = None, avoid_shirts: set[str] | None = None
) -> Appearance:
    """Draw an appearance; `avoid_shirts` forces a shirt colour the instruction can tell apart."""
    names = [s for s in SHIRT_COLOURS if not avoid_shirts or s not in avoid_shirts]
    if not names:
        raise ValueError(f"avoid_shirts={sorted(avoid_shirts or ())} leaves no shirt colour to draw")
    shirt = shirt or str(rng.choice(names))
    trousers = str(rng.choice([t for t in TROUSER_COLOURS if t != shirt] or list(TROUSER_COLOURS)))
    hc = str(rng.choice(list(HEIGHTS), p=[0.25, 0.5, 0.25]))
    lo, hi = HEIGHTS[hc]
    return Appearance(
        shirt=shirt,
        trousers=trousers,
        height_class=hc,
        height=float(rng.uniform(lo, hi)),
        build=str(rng.choice(list(BUILDS), p=[0.3, 0.45, 0.25])),
        hat=str(rng.choice(list(HAT_COLOURS))) if rng.random() < 0.35 else None,
        skin=int(rng.integers(len(SKIN_TONES))),
    )


def twin_of(a: Appearance, rng: np.random.Generator) -> Appearance:
    """Same describable attributes; only the exact height within the class and skin tone may differ."""
    lo, hi = HEIGHTS[a.height_class]
    return Appearance(a.shirt, a.trousers, a.height_class, float(rng.uniform(lo, hi)), a.build, a.hat, a.skin)


def describe(a: Appearance, rng: np.random.Generator) -> str:
    """A describing instruction, e.g. 'Follow the tall person in the red shirt and black trousers.'"""
    who = "person" if a.height_class == "average" else f"{a.height_class} person"
    if a.build == "broad" and rng.random() < 0.5:
        who = f"broad-shouldered {who}"
    clothes = f"the {a.shirt} shirt and {a.trousers} trousers"
    hat = f", wearing a {a.hat} hat" if a.hat else (" with no hat" if rng.random() < 0.2 else "")
    verb = str(rng.choice(["Follow", "Track", "Keep following", "Follow behind"]))
    return f"{verb} the {who} in {clothes}{hat}."
