"""One robot session's model state and its step: decode -> preprocess -> inference -> postprocess.

Dims: b batch, v views, s memory slots, p tokens per view, c planner width, l prompt length, m waypoints,
k waypoints left in a fallback plan, h/w model input pixels, H/W frame pixels.

Everything here runs on the inference worker thread, one session at a time (`Session` orders the calls);
nothing here touches the event loop. A step is split into `prepare` (checks, decode, preprocess, feeds) and
`finish` (memory push, fallback, velocity) so that the worker can run the graph on several sessions'
feeds at once (batching); the single-session path is `prepare` -> `Engine.step` -> `finish`.

Robot frame: +x forward, +y left, +yaw counter-clockwise; metres, seconds, radians.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from uss_client import protocol as P
from uss_client.protocol import ProtocolError

from uss_serve import core
from uss_serve import model_config as mc
from uss_serve.dead_reckoning import dead_reckon
from uss_serve.engine import Engine
from uss_serve.prompt_encoding import EncodedPrompt, PromptSpec, encode
from uss_serve.step_parsing import StepRequest
from uss_serve.velocity import VelocityLimits, plan_to_velocity

PRESENCE_THRESHOLD = 0.5  # paper: fall back when every view's presence probability is below this


def _ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)


@dataclass
class Prepared:
    """A step ready for the graph: its feeds (batch axis of 1) and what `finish` needs. A session waiting for a
    target has no feeds: its frames are checked for form on arrival and shown on the console, not decoded."""

    request: StepRequest
    feeds: dict[str, np.ndarray] | None
    timing: dict[str, float]
    sizes: list[tuple[int, int]]  # (H, W) per view of the request's frames


@dataclass
class Observed:
    """The last frames a session stepped and the reply they got: what the operator console shows and prompts on."""

    frames: list[np.ndarray | bytes]  # as the client sent them: uint8 [H, W, 3] or JPEG bytes
    sizes: list[tuple[int, int]]  # (H, W) per view
    seq: int
    timestamp: float  # seconds, robot clock
    reply: dict[str, Any]  # the result message


class TrackState:
    """Memory bank, prompt, geometry, previous plan and command of one session."""

    def __init__(self, engine: Engine, limits: VelocityLimits) -> None:
        cfg = engine.config
        self.engine = engine
        self.cfg = cfg
        self.limits = limits
        self.bank = core.MemoryBank(cfg.views, cfg.memory_length, cfg.num_tokens, cfg.dim, "float32")
        self.images = np.empty((1, cfg.views, 3, cfg.image_size, cfg.image_size), np.float32)  # reused buffer
        self.prompt: EncodedPrompt | None = None
        self.intrinsics = np.tile(mc.default_intrinsics(cfg), (cfg.views, 1))  # [v, 4] model-input pixels
        self.poses = mc.default_poses(cfg.views)  # [v, 7]
        self.geometry_valid = False
        self.epoch = 0
        self.seq = -1  # last stepped seq of this epoch
        self.timestamp: float | None = None  # robot clock of the last stepped frames
        self.plan: np.ndarray | None = None  # f32 [k, 2] metres, robot frame of the last step: the last command's plan
        self.command: np.ndarray | None = None  # f64 [3], the last command (vx, vy m/s, yaw rate rad/s)
        self.dropped = 0
        self.steps = 0
        # The operator console: the last stepped frames and reply, the frames a target is being drawn on, the Stop
        # button, and the epoch a console prompt replaced (steps the client sent in it are still taken).
        self.observed: Observed | None = None
        self.pinned: Observed | None = None
        self.console_stop = False
        self.adopted_epoch: int | None = None
        self.prompt_summary: dict[str, Any] | None = None  # the prompt as the console lists it
        self.client_rtt_ms: float | None = None  # the robot's own round trip, as its last step reported it
        self.step_times: collections.deque[float] = collections.deque(maxlen=20)  # server clock, for the FPS

    # --- stages ----------------------------------------------------------------------------------------
    def decode_and_preprocess(self, request: StepRequest, timing: dict[str, float]) -> list[tuple[int, int]]:
        """The request's frames -> self.images [1, v, 3, h, w]; returns each view's (H, W).

        All-JPEG frames take the Rust core's fused path (each view decoded at the smallest DCT scale that still
        covers the model input, then resized): `decode_ms` is then decode and resize together, `preprocess_ms`
        0. Frames with a raw view are decoded, then resized, and timed apart."""
        pre, frames, sizes = self.engine.preprocess, request.frames, request.frame_sizes()
        if all(isinstance(f, bytes) for f in frames):
            t0 = time.perf_counter()
            try:
                core.preprocess_jpeg(frames, pre.size, pre.mean, pre.std, out=self.images[0], antialias=pre.antialias)
            except ValueError as exc:
                raise ProtocolError("bad_image", f"frames are not decodable JPEG: {str(exc)[:200]}") from None
            timing["decode_ms"], timing["preprocess_ms"] = _ms(time.perf_counter() - t0), 0.0
            return sizes
        t0 = time.perf_counter()
        decoded = []
        for i, frame in enumerate(frames):
            if isinstance(frame, bytes):
                try:
                    frame = core.decode_jpeg(frame)
                except ValueError as exc:
                    raise ProtocolError("bad_image", f"frames[{i}] is not decodable JPEG: {str(exc)[:200]}") from None
            decoded.append(frame)
        t1 = time.perf_counter()
        try:
            core.preprocess(decoded, pre.size, pre.mean, pre.std, out=self.images[0], antialias=pre.antialias)
        except ValueError as exc:  # e.g. a frame side beyond what the resizer takes
            raise ProtocolError("bad_image", f"frames cannot be preprocessed: {str(exc)[:200]}") from None
        timing["decode_ms"] = _ms(t1 - t0)
        timing["preprocess_ms"] = _ms(time.perf_counter() - t1)
        return sizes

    def _feeds(self, prompt_tokens: np.ndarray, prompt_mask: np.ndarray) -> dict[str, np.ndarray]:
        # The anchor slot's age is never read: the graph gives that slot a learned anchor embedding instead.
        ages = self.bank.ages(batched=True)  # [1, s] frames
        return {
            "images": self.images,
            "prompt_tokens": prompt_tokens[None],
            "prompt_mask": prompt_mask[None],
            "memory": self.bank.storage(batched=True),  # [1, v, s, p, c], zero-copy: the ring as it lies
            "memory_age": ages,
            "memory_valid": self.bank.valid(batched=True),  # [1, s]
            "intrinsics": self.intrinsics[None],
            "poses": self.poses[None],
            "geometry_valid": np.array([self.geometry_valid]),
        }

    def prepare(self, request: StepRequest) -> Prepared:
        """Checks against the session's epoch and order, then decode and preprocess. Raises ProtocolError."""
        started = time.perf_counter()
        if request.epoch is not None and request.epoch not in (self.epoch, self.adopted_epoch):
            if request.epoch < self.epoch:
                raise ProtocolError(
                    "stale_epoch",
                    f"step of epoch {request.epoch}; the session is at epoch {self.epoch} "
                    "after a reset or re-prompt (use the epoch of the last reply)",
                )
            raise ProtocolError("bad_field", f"step epoch {request.epoch} is ahead of the session's {self.epoch}")
        if request.seq <= self.seq:
            raise ProtocolError(
                "out_of_order", f"seq {request.seq} must be greater than the last stepped seq {self.seq}"
            )
        if self.timestamp is not None and request.timestamp <= self.timestamp:
            raise ProtocolError(
                "out_of_order",
                f"timestamp {request.timestamp} must be after the last step's {self.timestamp} (seconds, robot clock)",
            )
        timing = {"queue_ms": _ms(started - request.received)}
        if self.prompt is None:  # waiting for a target: nothing is stepped, so nothing is decoded
            return Prepared(request, None, timing, request.frame_sizes())
        sizes = self.decode_and_preprocess(request, timing)
        return Prepared(request, self._feeds(self.prompt.tokens, self.prompt.mask), timing, sizes)

    def finish(self, prepared: Prepared, outputs: dict[str, np.ndarray], inference_s: float) -> dict[str, Any]:
        """Postprocess one session's slice of the step outputs (batch axis of 1) into a result message."""
        t0 = time.perf_counter()
        waypoints = np.asarray(outputs["waypoints"][0], np.float32)  # [m, 2] metres, robot frame, waypoint_dt apart
        logits = np.asarray(outputs["presence_logits"][0], np.float64)  # [v]
        presence = (1.0 / (1.0 + np.exp(-logits))).astype(np.float32)
        self.bank.push(outputs["frame_tokens"][0])  # [v, p, c]; push takes any layout, copies once into the ring

        request = prepared.request
        dt = None if self.timestamp is None else request.timestamp - self.timestamp  # seconds since the last step
        fallback = bool(np.all(presence < PRESENCE_THRESHOLD))
        plan = self._fallback_plan(dt) if fallback else waypoints
        command = self._velocity(plan, dt)  # (vx, vy m/s, yaw rate rad/s)
        hold = None
        if self.console_stop:  # the model goes on stepping (memory, plan); the robot is told to stand
            command, hold = np.zeros(3), P.HOLD_CONSOLE_STOP
        self.plan, self.command = plan, command
        prepared.timing["inference_ms"] = _ms(inference_s)
        return self._reply(prepared, t0, waypoints, presence, command, plan, fallback, hold)

    def finish_waiting(self, prepared: Prepared) -> dict[str, Any]:
        """The result of a step of a session with no target yet: zero velocity, held until the console names one."""
        m, v = self.cfg.num_waypoints, self.cfg.views
        zeros = np.zeros((m, 2), np.float32)
        plan = np.zeros((0, 2), np.float32)
        return self._reply(
            prepared, time.perf_counter(), zeros, np.zeros(v, np.float32), np.zeros(3), plan, False, P.HOLD_NO_TARGET
        )

    def _reply(
        self,
        prepared: Prepared,
        t0: float,
        waypoints: np.ndarray,
        presence: np.ndarray,
        command: np.ndarray,
        plan: np.ndarray,
        fallback: bool,
        hold: str | None,
    ) -> dict[str, Any]:
        """The result message of a finished step; the session's order, counters and console view move on."""
        request = prepared.request
        self.seq, self.timestamp = request.seq, request.timestamp
        self.steps += 1
        timing = prepared.timing
        timing["postprocess_ms"] = _ms(time.perf_counter() - t0)
        timing["total_ms"] = _ms(time.perf_counter() - request.received)
        reply = {
            P.F_TYPE: P.RESULT,
            P.F_EPOCH: self.epoch,
            P.F_SEQ: request.seq,
            P.F_TIMESTAMP: request.timestamp,
            P.R_WAYPOINTS: waypoints,
            P.R_PRESENCE: presence,
            P.R_VELOCITY: command.astype(np.float32),
            P.R_PLAN: plan.astype(np.float32),
            P.R_FALLBACK: fallback,
            P.R_HOLD: hold,
            P.R_DROPPED: self.dropped,
            P.R_TIMING: {name: timing.get(name, 0.0) for name in P.TIMING_FIELDS},
        }
        self.observed = Observed(request.frames, prepared.sizes, request.seq, request.timestamp, reply)
        if request.last_rtt_ms is not None:
            self.client_rtt_ms = request.last_rtt_ms
        self.step_times.append(time.perf_counter())
        if request.request_id is not None:
            reply = {**reply, P.F_ID: request.request_id}
        return reply

    def step(self, request: StepRequest) -> dict[str, Any]:
        prepared = self.prepare(request)
        if prepared.feeds is None:
            return self.finish_waiting(prepared)
        t0 = time.perf_counter()
        outputs = self.engine.step(prepared.feeds)
        return self.finish(prepared, outputs, time.perf_counter() - t0)

    # --- fallback and velocity -------------------------------------------------------------------------
    def _fallback_plan(self, dt: float | None) -> np.ndarray:
        """The previous plan, dead-reckoned into the current robot frame and shifted by one waypoint."""
        if self.plan is None or len(self.plan) == 0:
            return np.zeros((0, 2), np.float32)
        plan = self.plan.astype(np.float64)
        if self.command is not None and dt is not None:
            plan = dead_reckon(plan, self.command, dt)
        return plan[1:].astype(np.float32)

    def _velocity(self, plan: np.ndarray, dt: float | None) -> np.ndarray:
        return plan_to_velocity(plan, self.cfg.waypoint_dt, self.limits, self.command, dt)

    # --- opening an epoch: start and re-prompt -----------------------------------------------------------
    def open(
        self,
        spec: PromptSpec | None,
        request: StepRequest,
        intrinsics: np.ndarray | None = None,
        poses: np.ndarray | None = None,
        new_epoch: bool = False,
    ) -> dict[str, Any]:
        """Encode the prompt on the request's frames, clear the memory, and step those frames as the first step.
        Without a prompt (`spec` None) the session waits for the console to name a target.

        Nothing of the session changes until the prompt is encoded, so a refused re-prompt (a box off the
        frame, an empty mask) leaves the session as it was.
        """
        started = time.perf_counter()
        timing = {"queue_ms": _ms(started - request.received)}
        sizes = self.decode_and_preprocess(request, timing)
        t0 = time.perf_counter()
        prompt = None
        if spec is not None:
            frame_tokens = None if spec.kind == "text" else self.unprompted_frame_tokens()
            prompt = encode(self.engine, spec, sizes[spec.view], frame_tokens)
        prompt_s = time.perf_counter() - t0

        self.prompt = prompt
        self.prompt_summary = None if spec is None else describe_prompt(spec)
        if intrinsics is not None:
            self._set_geometry(intrinsics, poses, sizes)
        self._clear(new_epoch)
        if prompt is None:
            return self.finish_waiting(Prepared(request, None, timing, sizes))
        prepared = Prepared(request, self._feeds(prompt.tokens, prompt.mask), timing, sizes)
        t1 = time.perf_counter()
        outputs = self.engine.step(prepared.feeds)
        reply = self.finish(prepared, outputs, time.perf_counter() - t1)
        reply[P.R_TIMING]["prompt_ms"] = _ms(prompt_s)
        return reply

    def pin(self) -> Observed:
        """Keep the last stepped frames for the console to draw a target on (they stay while newer frames step)."""
        if self.observed is None:
            raise ProtocolError("no_session", "the session has stepped no frames yet")
        self.pinned = self.observed
        return self.pinned

    def open_on_pinned(self, spec: PromptSpec) -> dict[str, Any]:
        """The console's (re-)prompt on the pinned frames: a new epoch, as a client's re-prompt would open.

        The client does not know of it until its next reply, so its steps in flight carry the epoch this one
        replaces; they are newer than the pinned frames and are taken into the new epoch (`adopted_epoch`).
        """
        if self.pinned is None:
            raise ProtocolError("missing_field", "freeze the live view first: the target is drawn on frozen frames")
        pinned, replaced = self.pinned, self.epoch
        reply = self.open(
            spec,
            StepRequest(list(pinned.frames), pinned.timestamp, pinned.seq, None, sizes=pinned.sizes),
            new_epoch=True,
        )
        self.adopted_epoch = replaced
        return reply

    def unprompted_frame_tokens(self) -> np.ndarray:
        """The projected tokens f32 [v, p, c] of the frames last preprocessed, which spatial prompts (point, box,
        mask) pool from.

        They depend on neither the prompt nor the memory: one run with no prompt and every memory slot masked
        gives them.
        """
        l = self.cfg.prompt_length
        feeds = self._feeds(np.zeros((l, self.cfg.dim), np.float32), np.zeros(l, bool))
        feeds["memory_valid"] = np.zeros_like(feeds["memory_valid"])
        return self.engine.step(feeds)["frame_tokens"][0]

    def _clear(self, new_epoch: bool) -> None:
        """Empty the memory (re-setting a mask prompt's anchor) and forget plan and command."""
        self.bank.reset()
        if self.prompt is not None and self.prompt.anchor is not None:
            self.bank.set_anchor(self.prompt.anchor)  # [p, c] into every view's anchor slot
        if new_epoch:
            self.epoch += 1
        self.adopted_epoch = None
        self.seq, self.timestamp, self.plan, self.command, self.steps = -1, None, None, None, 0

    def reset(self) -> int:
        """Forget memory, plan and command; keep the prompt (a mask prompt's anchor stays). New epoch."""
        self._clear(new_epoch=True)
        return self.epoch

    def _set_geometry(self, intrinsics: np.ndarray, poses: np.ndarray, sizes: list[tuple[int, int]]) -> None:
        """Intrinsics from the start frames' pixels to model-input pixels (the squash resize scales each axis)."""
        s = self.cfg.image_size
        scale = np.array([[s / w, s / h, s / w, s / h] for h, w in sizes], np.float32)  # (fx, fy, cx, cy)
        self.intrinsics = (intrinsics * scale).astype(np.float32)
        self.poses = poses.astype(np.float32)
        self.geometry_valid = True


def describe_prompt(spec: PromptSpec) -> dict[str, Any]:
    """A prompt as the console lists it: its type and view, and its text, point or box (a mask by its area)."""
    summary: dict[str, Any] = {"type": spec.kind, "view": spec.view}
    if spec.text is not None:
        summary["text"] = spec.text.text
    elif spec.point is not None:
        summary["point"] = [float(v) for v in spec.point]
    elif spec.box is not None:
        summary["box"] = [float(v) for v in spec.box]
    elif isinstance(spec.mask, np.ndarray):
        summary["mask_pixels"] = int(np.count_nonzero(spec.mask))
    return summary
