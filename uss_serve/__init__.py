"""uss-serve: the USS inference server and its Rust hot path.

The compiled extension lives in the private submodule `uss_serve._core`; its public functions are
re-exported by `uss_serve.core` once built.
"""

__version__ = "0.1.0"
