"""First-frame target prompts of every type, produced the way the USS paper produces them (appendix A).

  box    the eight corners of a coarse upright cuboid around the target, projected into the prompted view;
         the box is their pixel extent, clipped to the image;
  point  a conservative torso point (chest height above the target's base) projected into the view;
  mask   the target's pixels in the rendered segmentation of the view (the paper runs SAM2 on the real
         render; our simulator has the exact mask);
  text   the episode's instruction (describing for STT/DT, generic for AT).
Pixel coordinates follow the project's convention: (x, y) = (column, row), origin at the top-left corner
of the top-left pixel, in the pixels of the prompted view's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .world import World


@dataclass(frozen=True)
class Prompts:
    view: int  # the view all spatial prompts were drawn on
    text: str
    box: np.ndarray  # f32 [4] (x1, y1, x2, y2), pixels
    point: np.ndarray  # f32 [2] (x, y), pixels
    mask: np.ndarray  # bool [h, w]

    def as_message(self, kind: str) -> dict:
        """The prompt of one type as plain values (the session-start fields of the wire protocol)."""
        if kind == "text":
            return {"type": "text", "text": self.text, "view": self.view}
        if kind == "box":
            return {"type": "box", "box": self.box.astype(np.float32), "view": self.view}
        if kind == "point":
            return {"type": "point", "point": self.point.astype(np.float32), "view": self.view}
        if kind == "mask":
            return {"type": "mask", "mask": self.mask.astype(np.uint8), "view": self.view}
        raise ValueError(f"prompt type must be one of text, point, box, mask; got {kind!r}")


def make_prompts(world: World, text: str, view: int = 0, segmentation: np.ndarray | None = None) -> Prompts:
    """All prompts of the target (person 0) in `view` for the world as it stands now."""
    s = world.rig.image_size
    corners = world.cuboid(0)
    uv, z = world.rig.project(world.robot_pose, view, corners)
    if np.any(z <= 0.05):
        # Corners behind the camera have no meaningful projection: keep the ones in front and the image edge.
        uv = uv[z > 0.05]
    if len(uv) == 0:
        box = np.array([0, 0, 0, 0], dtype=np.float32)
    else:
        box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()], dtype=np.float64)
        box = np.clip(box, 0, s).astype(np.float32)
    pt_uv, _ = world.rig.project(world.robot_pose, view, world.torso_point(0)[None])
    point = np.clip(pt_uv[0], 0, s - 1e-3).astype(np.float32)
    seg = world.person_segmentation(view) if segmentation is None else segmentation
    return Prompts(view=view, text=text, box=box, point=point, mask=seg == 0)


def box_contains_mask(box: np.ndarray, mask: np.ndarray) -> bool:
    """Every mask pixel's centre lies inside the box."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return True
    return bool(
        cols.min() + 0.5 >= box[0]
        and cols.max() + 0.5 <= box[2]
        and rows.min() + 0.5 >= box[1]
        and rows.max() + 0.5 <= box[3]
    )


def point_on_mask(point: np.ndarray, mask: np.ndarray) -> bool:
    col, row = int(point[0]), int(point[1])
    return bool(0 <= row < mask.shape[0] and 0 <= col < mask.shape[1] and mask[row, col])
