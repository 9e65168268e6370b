"""An episode's first-frame prompt as a wire-protocol prompt (`uss_client.protocol`).

Shared by the two ways the simulator meets a server: `uss-eval --server` (server_policy.py) and
`uss-robot --source sim` (robot_plugin.py). Coordinates go out as plain floats in the prompted view's pixels.
"""

from __future__ import annotations

import numpy as np
from uss_client import protocol as P

from .prompts import Prompts


def protocol_prompt(prompts: Prompts, kind: str) -> dict:
    """The episode's prompt of type `kind` (text, point, box or mask) as the protocol's prompt message."""
    if kind == "text":
        return P.text_prompt(prompts.text)
    if kind == "point":
        return P.point_prompt(*prompts.point.tolist(), view=prompts.view)
    if kind == "box":
        return P.box_prompt(*prompts.box.tolist(), view=prompts.view)
    if kind == "mask":
        return P.mask_prompt(prompts.mask.astype(np.uint8), view=prompts.view)
    raise ValueError(f"prompt type must be one of {', '.join(P.PROMPT_TYPES)}, got {kind!r}")
