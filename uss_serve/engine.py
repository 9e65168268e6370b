"""ONNX Runtime sessions for the three USS graphs, the model's metadata, and warm-up.

One `Engine` per server: the step graph (every control step), the text graph and the prompt graph (once per
prompt) are loaded once and shared by all robot sessions. The inference worker thread is the only caller,
so the ORT intra-op thread budget (`--threads`) is never oversubscribed by concurrent runs.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from uss_serve import model_config as mc
from uss_serve.model_config import USSConfig
from uss_serve.tokenizer import vocab_sha256

log = logging.getLogger("uss_serve")

FORMAT_VERSION = 1  # of the "uss" metadata property the exporter writes


class ModelError(RuntimeError):
    """The model files cannot be served (missing, not a USS export, or not matching the graph contract)."""


@dataclass(frozen=True)
class Preprocess:
    """How frames become model input, as the exporter wrote it into the metadata."""

    size: tuple[int, int]  # (h, w) pixels
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    antialias: bool  # "bilinear-antialias" (PIL-style) vs plain bilinear


def _providers(device: str) -> list[str]:
    available = ort.get_available_providers()
    if device == "cpu":
        return ["CPUExecutionProvider"]
    if "CUDAExecutionProvider" not in available:
        raise ModelError(
            "--device cuda: this ONNX Runtime has no CUDAExecutionProvider "
            f"(available: {', '.join(available)}); install onnxruntime-gpu with a matching CUDA, or use --device cpu"
        )
    return ["CUDAExecutionProvider", "CPUExecutionProvider"]


class Engine:
    """The loaded model: config, metadata and one ORT session per graph."""

    def __init__(self, model_path: Path | str, device: str = "cpu", threads: int = 1) -> None:
        path = Path(model_path)
        if not path.is_file():
            raise ModelError(f"--model: no file at {str(path)!r} (expected the step graph NAME.onnx of a USS export)")
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be an int >= 1, got {threads!r}")
        self.path = path
        self.device = device
        self.threads = threads
        providers = _providers(device)

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # ORT warnings about unused initialisers are noise for an operator

        try:
            self._step = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
        except Exception as exc:  # ORT raises its own exception types
            raise ModelError(f"--model: ONNX Runtime cannot load {path.name!r}: {exc}") from None
        self.metadata = self._read_metadata(self._step, path)
        self.config = USSConfig.from_dict(self.metadata["config"])
        graphs = self.metadata.get("graphs", {})
        self._text = self._load_beside(path, graphs, "text", opts, providers)
        self._prompt = self._load_beside(path, graphs, "prompt", opts, providers)
        self.providers = self._step.get_providers()

        self._check_contract(self._step, mc.STEP_INPUTS, mc.STEP_OUTPUTS, "step", optional=tuple(mc.STEP_OUTPUTS_SINCE))
        self._check_contract(self._text, mc.TEXT_INPUTS, mc.TEXT_OUTPUTS, "text")
        self._check_contract(self._prompt, mc.PROMPT_INPUTS, mc.PROMPT_OUTPUTS, "prompt")
        self.preprocess = self._read_preprocess()
        self._check_tokenizer()

    # --- loading ---------------------------------------------------------------------------------------
    @staticmethod
    def _read_metadata(session: ort.InferenceSession, path: Path) -> dict[str, Any]:
        raw = session.get_modelmeta().custom_metadata_map.get("uss")
        if raw is None:
            raise ModelError(f"--model: {path.name!r} has no 'uss' metadata property; is it a uss-export output?")
        try:
            meta = json.loads(raw)
        except json.JSONDecodeError:
            raise ModelError(f"--model: the 'uss' metadata of {path.name!r} is not JSON") from None
        if meta.get("format_version") != FORMAT_VERSION:
            raise ModelError(
                f"--model: metadata format_version {meta.get('format_version')!r}, this server reads {FORMAT_VERSION}"
            )
        for key in ("config", "graphs", "provenance", "tokenizer", "preprocess"):
            if key not in meta:
                raise ModelError(f"--model: the 'uss' metadata of {path.name!r} lacks {key!r}")
        return meta

    @staticmethod
    def _load_beside(path: Path, graphs: dict, role: str, opts, providers) -> ort.InferenceSession:
        name = graphs.get(role)
        if not isinstance(name, str) or Path(name).name != name:
            raise ModelError(f"--model: metadata graphs.{role} must be a file name beside the model, got {name!r}")
        beside = path.parent / name
        if not beside.is_file():
            raise ModelError(f"--model: the {role} graph {name!r} is not beside {path.name!r}")
        try:
            return ort.InferenceSession(str(beside), sess_options=opts, providers=providers)
        except Exception as exc:
            raise ModelError(f"--model: ONNX Runtime cannot load the {role} graph {name!r}: {exc}") from None

    @staticmethod
    def _check_contract(
        session: ort.InferenceSession, inputs: tuple, outputs: tuple, role: str, optional: tuple = ()
    ) -> None:
        """The graph's inputs and outputs are the contract's; `optional` outputs may be absent (older exports)."""
        got_in = tuple(i.name for i in session.get_inputs())
        got_out = tuple(o.name for o in session.get_outputs())
        required = set(outputs) - set(optional)
        if set(got_in) != set(inputs) or not required <= set(got_out) <= set(outputs):
            raise ModelError(
                f"--model: the {role} graph has inputs {got_in} and outputs {got_out}; "
                f"the graph contract (uss_serve/model_config.py) expects {inputs} and {outputs}"
            )

    def _check_tokenizer(self) -> None:
        """The server tokenizes text itself: its vocabulary must be the one the text graph was exported with."""
        tok = self.metadata["tokenizer"]
        if tok.get("kind") != "clip-bpe" or tok.get("vocab_sha256") != vocab_sha256():
            raise ModelError(
                f"--model: the model's tokenizer {tok.get('kind')!r} (vocabulary sha256 "
                f"{str(tok.get('vocab_sha256'))[:12]}...) is not this server's CLIP BPE vocabulary"
            )
        if tok.get("context_length") != self.config.text.context_length:
            raise ModelError(
                f"--model: tokenizer context_length {tok.get('context_length')!r} does not match the "
                f"config's {self.config.text.context_length}"
            )

    def _read_preprocess(self) -> Preprocess:
        pre = self.metadata["preprocess"]
        size = tuple(int(s) for s in pre["size"])
        if size != (self.config.image_size, self.config.image_size):
            raise ModelError(f"--model: preprocess size {size} does not match the config's {self.config.image_size}")
        if pre.get("resize") not in ("bilinear-antialias", "bilinear"):
            raise ModelError(f"--model: unknown preprocess resize {pre.get('resize')!r}")
        return Preprocess(
            size=size, mean=tuple(pre["mean"]), std=tuple(pre["std"]), antialias=pre["resize"] == "bilinear-antialias"
        )

    # --- running ---------------------------------------------------------------------------------------
    def _run(self, session: ort.InferenceSession, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        names = [o.name for o in session.get_outputs()]
        return dict(zip(names, session.run(names, feeds), strict=True))

    def step(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Step graph: STEP_INPUTS -> waypoints [b, m, 2], presence_logits [b, v], frame_tokens [b, v, p, c]."""
        return self._run(self._step, feeds)

    def text(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Text graph: TEXT_INPUTS -> prompt_tokens [b, l, c], prompt_mask [b, l]."""
        return self._run(self._text, feeds)

    def prompt(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Prompt graph: PROMPT_INPUTS -> box_tokens, point_tokens, mask_anchor."""
        return self._run(self._prompt, feeds)

    def warm_up(self, rounds: int = 2) -> float:
        """Run every graph on the config's example inputs; returns the seconds taken."""
        start = time.perf_counter()
        cfg = self.config
        for _ in range(rounds):
            self.step(mc.example_step_inputs(cfg))
            self.text(mc.example_text_inputs(cfg))
            self.prompt(mc.example_prompt_inputs(cfg))
        return time.perf_counter() - start

    # --- description -----------------------------------------------------------------------------------
    @property
    def step_outputs(self) -> tuple[str, ...]:
        """The step graph's outputs: model_config.STEP_OUTPUTS, less those an older export predates."""
        return tuple(o.name for o in self._step.get_outputs())

    @property
    def provenance(self) -> dict[str, Any]:
        return self.metadata["provenance"]

    @property
    def untrained(self) -> bool:
        prov = self.provenance
        return prov.get("weights") == "seeded-random" or not prov.get("trained", False)

    def describe(self) -> str:
        """One line for the operator: model, weights provenance, device."""
        prov = self.provenance
        if self.untrained:
            weights = f"UNTRAINED seeded-random weights (seed {prov.get('seed')}): outputs are meaningless"
        else:
            weights = f"trained weights from {prov.get('source', 'a checkpoint')}"
        fp16 = ", fp16" if prov.get("fp16") else ""
        device = f"{self.device} ({', '.join(self.providers)}, {self.threads} threads)"
        return f"model {self.path.name} (config {self.config.name}{fp16}), {weights}, device {device}"
