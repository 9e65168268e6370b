"""Frame sources that live in other packages, found by entry point so that `uss_client` imports none of them.

The robot PC installs only this package; a source that needs more (the MuJoCo simulator) ships in its own
package and registers a *rig* factory under a name in the entry-point group `uss_client.sources`:

    # sim/pyproject.toml
    [project.entry-points."uss_client.sources"]
    sim = "uss_sim.robot_plugin:SimRig"

`uss-robot --source NAME` calls that factory with the source's options (for `sim`: seed, split, views,
image_size, from the `--sim-*` flags) and uses what it returns through `Rig`: its cameras as the frame
source, its robot as `--controller NAME`, and its own first-frame prompt with `--sim-prompt`.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any, Protocol

from uss_client.controllers import Controller
from uss_client.sources import FrameSource

SOURCE_GROUP = "uss_client.sources"
# What to install for the plugin sources this project ships, for the error that says a name is not registered.
INSTALL_HINTS = {"sim": "the simulator package uss-sim (pip install ./sim from the uss-serve repository, with MuJoCo)"}


class Rig(Protocol):
    """A camera rig and the robot it is mounted on, opened by a plugin source."""

    def source(self) -> FrameSource:
        """The rig's cameras (one view per camera)."""

    def controller(self) -> Controller:
        """The robot that executes the commands (robot frame; m/s, m/s, rad/s)."""

    def prompt(self, kind: str) -> dict[str, Any]:
        """The rig's own first-frame prompt of a type (text, point, box, mask), as a protocol prompt."""

    def close(self) -> None: ...


def open_rig(name: str, **options: Any) -> Rig:
    """The rig of the plugin source `name`, made with `options`. Raises RuntimeError saying what to install when
    no installed package registers `name` in the group, or when the plugin fails to import."""
    found = [ep for ep in entry_points(group=SOURCE_GROUP) if ep.name == name]
    if not found:
        needs = INSTALL_HINTS.get(name, f"a package that provides the {name!r} source")
        raise RuntimeError(
            f"--source {name} needs {needs}: no installed package registers {name!r} in the entry-point group "
            f"{SOURCE_GROUP!r} (an editable install made before it registered there must be reinstalled)"
        )
    entry = found[0]
    try:
        factory = entry.load()
    except ImportError as exc:  # the plugin's package is there, one of its own dependencies is not
        raise RuntimeError(f"--source {name}: its plugin {entry.value} cannot be imported ({exc})") from None
    return factory(**options)
