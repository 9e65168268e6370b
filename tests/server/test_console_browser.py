"""The operator console in a real headless Chromium, on a real `uss-serve` (with a token) and a real `uss-robot`
streaming videos with `--prompt-from console`: log in, open the session, draw a box on the frozen live
view, Track, watch the overlays follow, Stop and Release; a wrong token is refused."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from browser_harness import chromium_or_skip
from server_harness import ServerProcess
from uss_client import protocol as P

TOKEN = "console-browser-test"
SIZE = (320, 240)  # frame (width, height)
BOX = (80.0, 40.0, 240.0, 200.0)  # the box the test draws, frame pixels


def _videos(root: Path, views: int) -> list[Path]:
    """Per view, a 10-frame video (lossless FFV1) of a red figure walking across a blue-grey room."""
    import cv2

    videos = []
    for v in range(views):
        path = root / f"view{v}.avi"
        out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10, SIZE)
        for i in range(10):
            frame = np.full((SIZE[1], SIZE[0], 3), (90, 90, 140), np.uint8)
            x = 100 + 4 * i + 8 * v
            frame[50:200, x : x + 50] = (200, 40, 40)
            out.write(np.ascontiguousarray(frame[..., ::-1]))  # OpenCV writes BGR
        out.release()
        videos.append(path)
    return videos


def _wait(condition, what: str, timeout: float = 30.0):
    """`condition()`'s first truthy value; an element not there yet, or gone with the page it was on, is a retry."""
    from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            value = condition()
        except (NoSuchElementException, StaleElementReferenceException):
            value = None
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _steps(log: Path) -> list[dict]:
    lines = log.read_text().splitlines() if log.exists() else []
    return [r for r in map(json.loads, lines) if r.get("kind") == "step" and r["outcome"] == "result"]


@pytest.fixture(scope="module")
def rig(tmp_path_factory, views_module):
    """(server, robot log path): a server with a token and a robot waiting for its target."""
    root = tmp_path_factory.mktemp("console")
    videos = _videos(root, views_module)
    log = root / "robot.jsonl"
    with ServerProcess(env={P.TOKEN_ENV: TOKEN}) as srv:
        args = [sys.executable, "-P", "-m", "uss_client.robot", "--server", srv.ws, "--source", "video", "--loop"]
        args += [a for video in videos for a in ("--input", str(video))]
        args += ["--prompt-from", "console", "--log-file", str(log), "--print-every", "0", "--duration", "300"]
        robot = subprocess.Popen(args, env={**os.environ, P.TOKEN_ENV: TOKEN})
        try:
            _wait(lambda: _steps(log), "the robot's first steps")
            yield srv, log
        finally:
            robot.terminate()
            robot.wait(timeout=15)


@pytest.fixture(scope="module")
def views_module():
    from server_harness import model_config, model_file

    return model_config(model_file()).views


@pytest.fixture(scope="module")
def browser():
    driver = chromium_or_skip()
    yield driver
    driver.quit()


def _api(srv, path: str = "") -> dict:
    return httpx.get(f"{srv.http}/console/api/sessions{path}", headers={"authorization": f"Bearer {TOKEN}"}).json()


def test_the_console_in_a_browser(rig, browser):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    srv, log = rig
    find = browser.find_element

    # A wrong token is refused; the right one opens the console.
    browser.get(srv.http + "/console")
    find(By.ID, "token").send_keys("not-the-token")
    find(By.ID, "login-button").click()
    assert "Wrong token" in _wait(lambda: find(By.ID, "message").text, "the refusal")
    find(By.ID, "token").send_keys(TOKEN)
    find(By.ID, "login-button").click()

    card = _wait(lambda: browser.find_elements(By.CSS_SELECTOR, ".card"), "the session card")[0]
    assert "waiting for a target" in card.text
    session_id = card.get_attribute("data-id")
    assert all(r["hold"] == P.HOLD_NO_TARGET and r["told"] == [0.0, 0.0, 0.0] for r in _steps(log))
    card.click()

    # The live view shows the frames the server stepped; freeze them and drag a box on view 0.
    canvas = find(By.CSS_SELECTOR, 'canvas[data-view="0"]')
    _wait(lambda: canvas.get_property("width") == SIZE[0], "view 0's frame on its canvas")
    find(By.ID, "freeze").click()
    _wait(lambda: find(By.ID, "naming").is_displayed(), "the naming tools")
    _wait(lambda: "frozen" in find(By.ID, "status").text, "the frozen frames")
    rect = browser.execute_script("return arguments[0].getBoundingClientRect().toJSON()", canvas)
    scale = rect["width"] / SIZE[0]

    def offset(x: float, y: float) -> tuple[int, int]:  # Selenium's offsets are from the element's centre
        return round(x * scale - rect["width"] / 2), round(y * scale - rect["height"] / 2)

    x1, y1, x2, y2 = BOX
    drag = ActionChains(browser).move_to_element_with_offset(canvas, *offset(x1, y1)).click_and_hold()
    drag.move_to_element_with_offset(canvas, *offset((x1 + x2) / 2, (y1 + y2) / 2))
    drag.move_to_element_with_offset(canvas, *offset(x2, y2)).release().perform()
    track = find(By.ID, "track")
    _wait(track.is_enabled, "the Track button")
    track.click()
    _wait(lambda: "tracking" in find(By.ID, "status").text, "the console's confirmation")

    # The session is prompted with that box (within the rounding of the drag to screen pixels), on view 0.
    prompt = _api(srv, f"/{session_id}")["prompt"]
    assert prompt["type"] == "box" and prompt["view"] == 0
    assert np.allclose(prompt["box"], BOX, atol=1.5 / scale + 0.5), prompt["box"]
    # The overlays follow: the new epoch, the prompt, the state, the step counter and the presence labels.
    _wait(lambda: find(By.ID, "epoch").text == "1", "epoch 1 on the console")
    assert "box" in find(By.ID, "prompt-desc").text
    _wait(lambda: find(By.ID, "state").text in ("tracking", "fallback"), "the tracking state")
    before = find(By.ID, "rate").text
    _wait(lambda: find(By.ID, "rate").text != before, "the step counter to move")
    assert "presence 0." in find(By.ID, "presence-0").text
    # The robot's client took the console's target: its steps run in epoch 1, no longer held.
    _wait(lambda: any(r["epoch"] == 1 and r["hold"] is None for r in _steps(log)), "the robot stepping epoch 1")

    # Stop holds the robot at zero velocity (the model still steps); Release lets it go on.
    find(By.ID, "stop").click()
    _wait(lambda: find(By.ID, "state").text == "STOPPED", "the STOPPED badge")
    stopped_at = len(_steps(log))
    _wait(lambda: len(_steps(log)) > stopped_at + 5, "steps after Stop")
    held = _steps(log)[stopped_at + 1 :]  # the step in flight at the click may not be held
    assert held and all(r["hold"] == P.HOLD_CONSOLE_STOP and r["told"] == [0.0, 0.0, 0.0] for r in held)
    find(By.ID, "release").click()
    _wait(lambda: find(By.ID, "state").text != "STOPPED", "the release")
    released_at = len(_steps(log))
    _wait(lambda: any(r["hold"] is None for r in _steps(log)[released_at + 1 :]), "steps no longer held")


def test_without_the_token_the_console_shows_only_the_login(rig, browser):
    srv, _ = rig
    browser.delete_all_cookies()
    browser.get(srv.http + "/console")
    assert browser.find_elements("id", "login") and not browser.find_elements("id", "session-cards")
    api = httpx.get(srv.http + "/console/api/sessions")
    assert api.status_code == 401 and api.json()["code"] == "unauthorized"


def test_what_robots_send_is_shown_as_text_never_run(rig, browser):
    """A prompt is the robot's text: shown literally on the console, never parsed as the page's HTML."""
    from selenium.webdriver.common.by import By
    from server_harness import WsClient, make_frames

    srv, _ = rig
    hostile = '<img src=x onerror="window.pwned=1">'
    with WsClient(srv, token=TOKEN) as ws:
        views = ws.metadata["views"]
        reply = ws.request(P.start_message(P.text_prompt(hostile), make_frames(views, 0), 0.0))
        assert reply["type"] == P.SESSION, reply
        browser.get(srv.http + "/console")
        if browser.find_elements(By.ID, "token"):  # logged out by the test before
            browser.find_element(By.ID, "token").send_keys(TOKEN)
            browser.find_element(By.ID, "login-button").click()
        card = _wait(lambda: browser.find_elements(By.CSS_SELECTOR, f'.card[data-id="{reply["session_id"]}"]'), "card")
        assert hostile in card[0].text
        assert not browser.find_elements(By.CSS_SELECTOR, '.card img[src="x"]')
        assert browser.execute_script("return window.pwned") is None
