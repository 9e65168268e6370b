"""Camera frames for the robot client: Intel RealSense, video files, image folders (sources of other packages,
such as the simulator's, come in as plugins: plugins.py). One or several views; every read returns one uint8 RGB
frame per view.

Newest frame only: a live camera read drains the driver's queue and returns the latest frame, so a slow link
never makes the client send old frames. File sources return their next frame on each read, so a file is
played at the control rate, every frame once, in order (what a test or a replay needs).

Optional libraries are imported when a source is opened, never at import time: the robot PC needs only
the source it uses (pyrealsense2, OpenCV, Pillow), and a missing one gets an error that says what to install.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
# OpenCV camera axes (+z optical axis, +x right, +y down) -> robot frame (+x forward, +y left, +z up), as
# the quaternion (qw, qx, qy, qz) of a forward-looking camera; see model_config.default_poses.
FORWARD_CAMERA_QUAT = (0.5, -0.5, 0.5, -0.5)
# Unitree G1 chest RealSense, camera-in-robot (x, y, z metres + quaternion): an approximation of the mount;
# measure your robot and pass --camera-pose.
G1_CHEST_POSE = (0.08, 0.0, 1.05, *FORWARD_CAMERA_QUAT)


class EndOfStream(Exception):
    """The source has no more frames (end of a video or image folder, or the end of a simulated episode)."""


@dataclass
class Capture:
    frames: list[np.ndarray]  # one uint8 [H, W, 3] RGB frame per view
    timestamp: float  # seconds: the protocol timestamp (the robot's monotonic clock; simulated time in sim)
    captured: float  # time.monotonic() when the frames were taken: how fresh a command computed from them is
    index: int  # frames read from this source so far, from 0


class FrameSource:
    """Base class: `views`, optional geometry, `read()` and `close()`; usable as a context manager."""

    name = "source"
    # True when reads must stay on the thread that opened the source (an OpenGL context is bound to it);
    # otherwise the client reads in a worker thread so that a slow camera never blocks the network loop.
    same_thread = False

    def __init__(self, views: int) -> None:
        self.views = views
        self.intrinsics: np.ndarray | None = None  # f32 [v, 4] (fx, fy, cx, cy) in frame pixels
        self.poses: np.ndarray | None = None  # f32 [v, 7] camera-in-robot (x, y, z, qw, qx, qy, qz)
        self._count = 0

    def read(self) -> Capture:
        frames = self._read()
        now = time.monotonic()
        capture = Capture(frames, now, now, self._count)
        self._count += 1
        return capture

    def _read(self) -> list[np.ndarray]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _need(module: str, source: str, extra: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise RuntimeError(f"--source {source} needs {module}: pip install 'uss-client[{extra}]'") from None


# --- video files -------------------------------------------------------------------------------------------


class VideoSource(FrameSource):
    """One video file per view (OpenCV). `loop` starts the files again at their end."""

    name = "video"

    def __init__(self, paths: list[Path | str], loop: bool = False) -> None:
        if not paths:
            raise ValueError("--source video needs --input FILE (one per view)")
        super().__init__(len(paths))
        self.cv2 = _need("cv2", "video", "video")
        self.paths = [Path(p) for p in paths]
        self.loop = loop
        self._caps = []
        for path in self.paths:
            if not path.is_file():
                self.close()
                raise ValueError(f"--input: no video file at {str(path)!r}")
            cap = self.cv2.VideoCapture(str(path))
            if not cap.isOpened():
                self.close()
                raise ValueError(f"--input: OpenCV cannot open {str(path)!r} as a video")
            self._caps.append(cap)

    def _read(self) -> list[np.ndarray]:
        frames = []
        for path, cap in zip(self.paths, self._caps, strict=True):
            ok, bgr = cap.read()
            if not ok and self.loop:
                cap.set(self.cv2.CAP_PROP_POS_FRAMES, 0)
                ok, bgr = cap.read()
            if not ok:
                raise EndOfStream(f"end of video {path.name}")
            frames.append(np.ascontiguousarray(bgr[..., ::-1]))  # OpenCV decodes to BGR
        return frames

    def close(self) -> None:
        for cap in getattr(self, "_caps", []):
            cap.release()
        self._caps = []


# --- image folders -----------------------------------------------------------------------------------------


def _load_image(path: Path) -> np.ndarray:
    """uint8 RGB [H, W, 3] through Pillow, else OpenCV."""
    try:
        from PIL import Image
    except ImportError:
        cv2 = _need("cv2", "images", "video")
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"--input: cannot read image {str(path)!r}") from None
        return np.ascontiguousarray(bgr[..., ::-1])
    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"))
    except Exception as exc:  # Pillow raises several types for broken files
        raise ValueError(f"--input: cannot read image {str(path)!r}: {exc}") from None


class ImageFolderSource(FrameSource):
    """One folder of images per view, read in file-name order; the folders must hold as many images each."""

    name = "images"

    def __init__(self, folders: list[Path | str], loop: bool = False) -> None:
        if not folders:
            raise ValueError("--source images needs --input FOLDER (one per view)")
        super().__init__(len(folders))
        self.loop = loop
        self.files: list[list[Path]] = []
        for folder in map(Path, folders):
            if not folder.is_dir():
                raise ValueError(f"--input: no folder at {str(folder)!r}")
            files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise ValueError(f"--input: folder {str(folder)!r} holds no {'/'.join(IMAGE_SUFFIXES)} images")
            self.files.append(files)
        counts = {len(f) for f in self.files}
        if len(counts) != 1:
            shown = ", ".join(f"{f[0].parent.name}: {len(f)}" for f in self.files)
            raise ValueError(f"--input folders must hold as many images each (one per step), got {shown}")
        self.length = counts.pop()
        self._next = 0

    def _read(self) -> list[np.ndarray]:
        if self._next >= self.length:
            if not self.loop:
                raise EndOfStream(f"end of the {self.length} images")
            self._next = 0
        frames = [_load_image(files[self._next]) for files in self.files]
        self._next += 1
        return frames


# --- Intel RealSense ---------------------------------------------------------------------------------------


class RealSenseSource(FrameSource):
    """Colour streams of one or several RealSense cameras (D455 on the G1's chest), RGB8.

    serials: one camera per view, by serial number; empty = the one connected camera. The colour stream's
    intrinsics (in frame pixels) are sent with the session, with `poses` (camera-in-robot) beside them.
    """

    name = "realsense"

    def __init__(
        self,
        serials: list[str] | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        poses: np.ndarray | None = None,
        timeout_s: float = 2.0,
    ) -> None:
        serials = list(serials or [])
        super().__init__(max(1, len(serials)))
        for name, value in (("width", width), ("height", height), ("fps", fps)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"--{name} must be an int >= 1, got {value!r}")
        rs = _need("pyrealsense2", "realsense", "realsense")
        self.rs = rs
        self.timeout_ms = int(timeout_s * 1000)
        self._pipes = []
        intrinsics = []
        try:
            for serial in serials or [None]:
                config = rs.config()
                if serial is not None:
                    config.enable_device(serial)
                config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
                pipe = rs.pipeline()
                profile = pipe.start(config)
                self._pipes.append(pipe)
                intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
                intrinsics.append((intr.fx, intr.fy, intr.ppx, intr.ppy))
        except RuntimeError as exc:  # librealsense reports a missing or busy camera as RuntimeError
            self.close()
            which = ", ".join(serials) if serials else "the connected camera"
            raise RuntimeError(f"--source realsense: cannot start {which} at {width}x{height}@{fps}: {exc}") from None
        self.intrinsics = np.asarray(intrinsics, np.float32)
        if poses is None:
            poses = np.tile(np.asarray(G1_CHEST_POSE, np.float32), (self.views, 1))
        self.poses = np.asarray(poses, np.float32)

    def _read(self) -> list[np.ndarray]:
        frames = []
        for pipe in self._pipes:
            try:
                frameset = pipe.wait_for_frames(self.timeout_ms)
            except RuntimeError as exc:
                raise RuntimeError(f"RealSense gave no frame within {self.timeout_ms} ms: {exc}") from None
            while True:  # newest frame only: drop whatever queued up behind it
                newer = pipe.poll_for_frames()
                if not newer:
                    break
                frameset = newer
            color = frameset.get_color_frame()
            frames.append(np.array(color.get_data(), dtype=np.uint8, copy=True))
        return frames

    def close(self) -> None:
        for pipe in getattr(self, "_pipes", []):
            try:
                pipe.stop()
            except RuntimeError:
                pass
        self._pipes = []
