"""Reading a state dict saved in torch's legacy (pre-1.6, not zip) format without letting the file run code.

Recent torch refuses `weights_only=True` on that format, and `weights_only=False` alone would let the pickle call
anything. `load_state_dict_file` hands torch.load this module as its `pickle_module` instead: its Unpickler
resolves only the names a state dict of tensors needs (torch maps its storage types itself) and refuses any other.
Zip-format files take torch's own weights-only loader.
"""

from __future__ import annotations

import collections
import os
import pickle
import sys
import zipfile
from typing import Any

import torch

_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
}


class Unpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"{module}.{name}: a weight file may hold tensors only") from None


def load(file, **kwargs) -> Any:  # torch.load reads the legacy header's small pickles through this
    return Unpickler(file, **kwargs).load()


def load_state_dict_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    if zipfile.is_zipfile(path):
        return torch.load(path, map_location="cpu", weights_only=True)
    return torch.load(path, map_location="cpu", weights_only=False, pickle_module=sys.modules[__name__])
