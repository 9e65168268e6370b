"""The in-process baseline of `uss-bench`, run by the server package in a process of its own.

The baseline is the served model and the bench's frames through ONNX Runtime and the server's own Rust
kernels, with no server around them; it needs the server package and its model file, so it lives there
(`uss_serve.inprocess_bench`, whose docstring says what it measures) and this package never imports it.
When `uss_serve` is installed in this environment (found with `importlib.util.find_spec`, which imports
nothing), `InProcessBaseline` starts `python -m uss_serve.inprocess_bench` with this interpreter and speaks
its JSON lines: one description (or the reason it cannot run), then one result per measured window asked
for. The process waits on its input between windows, so the bench can interleave them with its own runs; being
a process of its own keeps its timing clear of the bench client's threads.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

SERVER_MODULE = "uss_serve.inprocess_bench"


class BaselineUnavailable(RuntimeError):
    """Why the baseline cannot run (no server package here, no model file, a different model than the server's)."""


class InProcessBaseline:
    """The baseline process for the server's model (`server_model`: its /v1/model "model" record) and the
    bench's frames (`views` per step, `size` (w, h) pixels, JPEG at `jpeg_quality` or raw when None).

    model: the model file (default: the server package's embedded model, when it is the one the server names);
    threads: ONNX Runtime threads (default: the usable cores, as uss-serve's default).
    Raises BaselineUnavailable with the reason when it cannot run."""

    def __init__(
        self,
        server_model: dict[str, Any],
        views: int,
        size: tuple[int, int],
        jpeg_quality: int | None,
        model: Path | None = None,
        threads: int | None = None,
    ) -> None:
        if importlib.util.find_spec("uss_serve") is None:
            raise BaselineUnavailable(
                "the server package uss_serve is not installed in this environment (the baseline runs the "
                "server's Rust kernels on its model: install uss-serve beside uss-client, or run uss-bench where "
                "the server is installed)"
            )
        cmd = [sys.executable, "-P", "-m", SERVER_MODULE, "--served-model", json.dumps(server_model)]
        cmd += ["--views", str(views), "--size", f"{size[0]}x{size[1]}"]
        if jpeg_quality is not None:
            cmd += ["--jpeg", "--jpeg-quality", str(jpeg_quality)]
        if model is not None:
            cmd += ["--model", str(model)]
        if threads is not None:
            cmd += ["--threads", str(threads)]
        self._stderr = tempfile.TemporaryFile()  # read only if it fails: a pipe nobody reads could fill and block
        self._proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, text=True, bufsize=1
        )
        try:
            first = self._receive("its description")
        except BaselineUnavailable:
            self.close()
            raise
        if not first.get("available"):
            self.close()
            raise BaselineUnavailable(str(first.get("reason") or f"{SERVER_MODULE} gave no reason: {first}"))
        self.description = {k: v for k, v in first.items() if k != "available"}

    def run(self, kind: str, seconds: float, warmup: float, min_steps: int) -> dict[str, Any]:
        """One measured window of prompt type `kind` (seconds, at least min_steps steps, after warmup seconds):
        {"prompt", "steps", "seconds", "latencies_ms"}. Raises BaselineUnavailable when the process failed."""
        request = {"prompt": kind, "seconds": seconds, "warmup": warmup, "min_steps": min_steps}
        try:
            self._proc.stdin.write(json.dumps(request) + "\n")
            self._proc.stdin.flush()
        except OSError:  # BrokenPipeError: it has exited
            raise BaselineUnavailable(f"{SERVER_MODULE} ended during the runs: {self._stderr_tail()}") from None
        result = self._receive(f"the {kind} window's result")
        if "error" in result:
            raise BaselineUnavailable(f"{SERVER_MODULE} refused a request: {result['error']}")
        return result

    def describe(self) -> dict[str, Any]:
        """model (path), threads, mode and what the mode measures, for the report."""
        return dict(self.description)

    def close(self) -> None:
        """End the process (its input closes, it exits) and free its files."""
        if self._proc.poll() is None:
            try:
                self._proc.stdin.close()
                self._proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()
        for stream in (self._proc.stdin, self._proc.stdout, self._stderr):
            try:
                stream.close()
            except OSError:  # BrokenPipeError flushing to a process that has gone
                pass

    def _receive(self, what: str) -> dict[str, Any]:
        line = self._proc.stdout.readline()
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            record = None
        if not isinstance(record, dict):
            if not line:  # end of its output: it has exited or is exiting; wait for its exit status
                try:
                    self._proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    pass
            raise BaselineUnavailable(
                f"{SERVER_MODULE} sent no JSON line for {what} (exit status {self._proc.poll()}): "
                f"{self._stderr_tail() or repr(line[:200])}"
            )
        return record

    def _stderr_tail(self, chars: int = 800) -> str:
        self._stderr.seek(0)
        text = self._stderr.read().decode(errors="replace").strip()
        return text[-chars:]
