"""The README's console screenshots: a real uss-serve, a simulated robot started with `--prompt-from console`, and
the console in headless Chromium naming the episode's target with a box.

    MUJOCO_GL=egl python scripts/console_screenshots.py [--out docs/figures] [--seed 1000007] [--split stt]

Writes console-naming.png (the box drawn on the frozen views), console-tracking.png (the session a few seconds
after Track) and console-sessions.png (the session list). Needs the system's chromium and
chromium-driver, and the uss-sim package.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import httpx  # noqa: E402
from browser_harness import chromium  # noqa: E402
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from uss_client.plugins import open_rig  # noqa: E402

from uss_serve.local_server import LocalServer  # noqa: E402
from uss_serve.settings import DEFAULT_MODEL  # noqa: E402

SIM_SIZE = 256  # rendered view side, pixels (the server resizes to the model's input)


def _wait(condition, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := condition():
            return value
        time.sleep(0.1)
    raise TimeoutError("the console did not show what was expected")


def _drag_box(browser, canvas, box: list[float]) -> None:
    """Drag `box` (frame pixels) on a view's canvas; Selenium's offsets are from the element's centre."""
    rect = browser.execute_script("return arguments[0].getBoundingClientRect().toJSON()", canvas)
    scale = rect["width"] / SIM_SIZE

    def at(x: float, y: float) -> tuple[int, int]:
        return round(x * scale - rect["width"] / 2), round(y * scale - rect["height"] / 2)

    chain = ActionChains(browser).move_to_element_with_offset(canvas, *at(box[0], box[1])).click_and_hold()
    chain.move_to_element_with_offset(canvas, *at(box[2], box[3])).release().perform()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("docs/figures"))
    p.add_argument("--seed", type=int, default=1000007, help="simulated episode")
    p.add_argument("--split", default="stt")
    args = p.parse_args()
    rig = open_rig("sim", seed=args.seed, split=args.split, views=3, image_size=SIM_SIZE)
    box = rig.prompt("box")["box"]  # the target's box on the episode's first frame
    rig.close()
    args.out.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory() as tmp, LocalServer(DEFAULT_MODEL, log=Path(tmp) / "serve.log") as server:
        robot = subprocess.Popen(
            [sys.executable, "-P", "-m", "uss_client.robot", "--server", server.ws_url, "--source", "sim",
             "--controller", "sim", "--sim-seed", str(args.seed), "--sim-split", args.split,
             "--sim-size", str(SIM_SIZE), "--prompt-from", "console", "--print-every", "0"],
        )  # fmt: skip
        browser = chromium(window=(1280, 1040))
        try:
            # Straight to the session and freeze at once: the target walks on while the robot waits, and the box
            # drawn is the one of the episode's first frame.
            api = server.http_url + "/console/api/sessions"
            session = _wait(lambda: httpx.get(api).json()["sessions"])[0]["id"]
            browser.get(f"{server.http_url}/console#{session}")
            canvas = _wait(lambda: browser.find_elements(By.CSS_SELECTOR, 'canvas[data-view="0"]'))[0]
            _wait(lambda: canvas.get_property("width") == SIM_SIZE)
            browser.find_element(By.ID, "freeze").click()
            _wait(lambda: "frozen" in browser.find_element(By.ID, "status").text)
            time.sleep(0.3)
            _drag_box(browser, canvas, box)
            browser.save_screenshot(str(args.out / "console-naming.png"))
            browser.find_element(By.ID, "track").click()
            time.sleep(3.0)
            browser.save_screenshot(str(args.out / "console-tracking.png"))
            browser.find_element(By.ID, "back").click()
            time.sleep(1.5)
            browser.save_screenshot(str(args.out / "console-sessions.png"))
        finally:
            browser.quit()
            robot.terminate()
            robot.wait(timeout=15)
    print(f"wrote console-sessions.png, console-naming.png, console-tracking.png to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
