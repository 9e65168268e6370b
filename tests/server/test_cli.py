"""`uss-serve`'s command line (its main(), in-process): --help names every flag, and what it cannot serve is refused
with exit status 2."""

import onnxruntime as ort
from server_harness import model_file


def test_cli_help_explains_every_flag(uss_serve_cli):
    done = uss_serve_cli("--help")
    assert done.returncode == 0
    for flag in (
        "--model",
        "--host",
        "--port",
        "--device",
        "--threads",
        "--max-sessions",
        "--session-idle-timeout",
        "--token",
        "--ssl-certfile",
        "--ssl-keyfile",
        "--max-payload-bytes",
        "--batch-max",
        "--max-forward",
        "--max-backward",
        "--max-lateral",
        "--max-yaw-rate",
        "--max-linear-accel",
        "--max-yaw-accel",
    ):
        assert flag in done.stdout, flag


def test_cli_refuses_what_it_cannot_serve(uss_serve_cli, tmp_path):
    done = uss_serve_cli("--model", str(tmp_path / "missing.onnx"))
    assert done.returncode == 2 and "no file at" in done.stderr
    (tmp_path / "junk.onnx").write_bytes(b"not onnx")
    done = uss_serve_cli("--model", str(tmp_path / "junk.onnx"))
    assert done.returncode == 2 and "cannot load" in done.stderr
    done = uss_serve_cli("--max-sessions", "0")
    assert done.returncode == 2 and "max_sessions must be >= 1" in done.stderr
    done = uss_serve_cli("--ssl-certfile", "cert.pem")
    assert done.returncode == 2 and "together" in done.stderr
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        done = uss_serve_cli("--model", str(model_file()), "--device", "cuda")
        assert done.returncode == 2 and "no CUDAExecutionProvider" in done.stderr and "--device cpu" in done.stderr
