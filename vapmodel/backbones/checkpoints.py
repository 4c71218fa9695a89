"""Reading official checkpoints safely and loading them strictly.

Official checkpoints are pickles: fairseq ones (AV-HuBERT) hold ``argparse.Namespace`` and
omegaconf config objects, Lightning ones hold hyper-parameters, openai-whisper ones a
``dims`` dict. Unpickling them normally imports (and may execute) whatever classes they
name, and fails when fairseq is not installed. :func:`load_checkpoint` uses a restricted
unpickler instead: tensors, storages and plain containers are rebuilt (the allow-list is
PyTorch's own ``weights_only`` list), every other class becomes an empty
:class:`SkippedObject` that keeps none of the pickled data and runs no code.

:func:`load_state_dict_strict` loads weights into a module and, when anything does not
fit, raises :class:`CheckpointError` listing every missing, unexpected and mis-shaped key
(the official loaders of several backbones skip mismatches silently).
"""

from __future__ import annotations

import pickle
import types
from collections.abc import Iterable, Mapping
from functools import cache
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

__all__ = [
    "CheckpointError",
    "SkippedObject",
    "load_checkpoint",
    "load_state_dict_strict",
    "sub_state_dict",
]


class CheckpointError(ValueError):
    """A checkpoint does not fit the module it is loaded into (the message lists why)."""


class SkippedObject:
    """Stand-in for a pickled object whose class is not allowed; it keeps no data.

    Each refused global gets its own subclass whose ``qualname`` names it, so a loaded
    checkpoint still shows what was there (``<skipped argparse.Namespace>``).
    """

    qualname = "?"

    def __new__(cls, *args: Any, **kwargs: Any) -> SkippedObject:
        return object.__new__(cls)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass

    def __setitem__(self, key: Any, value: Any) -> None:
        pass

    def append(self, item: Any) -> None:
        pass

    def extend(self, items: Iterable[Any]) -> None:
        pass

    def __repr__(self) -> str:
        return f"<skipped {self.qualname}>"


@cache
def _allowed_globals() -> dict[str, Any]:
    """PyTorch's ``weights_only`` allow-list: tensor rebuilders, storages, dtypes, containers."""
    from torch import _weights_only_unpickler

    return dict(_weights_only_unpickler._get_allowed_globals())


@cache
def _skipped_class(qualname: str) -> type[SkippedObject]:
    return type(qualname.rsplit(".", 1)[-1], (SkippedObject,), {"qualname": qualname})


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only allow-listed globals; others become SkippedObject."""

    def find_class(self, module: str, name: str) -> Any:
        qualname = f"{module}.{name}"
        allowed = _allowed_globals().get(qualname)
        return allowed if allowed is not None else _skipped_class(qualname)


def _restricted_pickle_module() -> types.ModuleType:
    """A stand-in for the ``pickle`` module that ``torch.load`` accepts as ``pickle_module``."""
    module = types.ModuleType("restricted_pickle")
    module.Unpickler = RestrictedUnpickler
    module.load = lambda file, **kwargs: RestrictedUnpickler(file, **kwargs).load()
    return module


def load_checkpoint(path: str | Path) -> Any:
    """Read a checkpoint on the CPU without importing the classes it names.

    ``.safetensors`` files are read with safetensors; anything else with ``torch.load``
    through :class:`RestrictedUnpickler` (zip and legacy formats).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path), device="cpu")
    return torch.load(
        path, map_location="cpu", pickle_module=_restricted_pickle_module(), weights_only=False
    )


def state_dict_of(
    checkpoint: Any, containers: tuple[str, ...] = ("weights", "state_dict", "model")
) -> dict[str, Any]:
    """The tensor dict inside a loaded checkpoint: the first of ``containers`` that holds a
    mapping (CPC_audio ``weights``, Lightning ``state_dict``, fairseq ``model``), else itself."""
    if isinstance(checkpoint, Mapping):
        for key in containers:
            if isinstance(checkpoint.get(key), Mapping):
                return dict(checkpoint[key])
    return dict(checkpoint)


def sub_state_dict(state: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    """The entries of ``state`` under ``prefix``, with the prefix removed."""
    return {key[len(prefix):]: value for key, value in state.items() if key.startswith(prefix)}


def _shape(value: Any) -> str:
    return str(tuple(value.shape)) if isinstance(value, Tensor) else type(value).__name__


def load_state_dict_strict(
    module: nn.Module,
    state: Mapping[str, Any],
    *,
    source: str = "checkpoint",
    ignore: tuple[str, ...] = (),
) -> None:
    """Load ``state`` into ``module``; every key must match in name and shape.

    ``ignore`` lists key prefixes that the checkpoint may hold but the module does not use
    (heads only needed for pre-training, another modality, ...). Raises
    :class:`CheckpointError` with the full lists of missing, unexpected and mis-shaped keys.
    """
    expected = module.state_dict()
    given = {key: value for key, value in state.items() if not key.startswith(ignore) or key in expected}
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    mismatched = sorted(
        f"{key}: checkpoint {_shape(given[key])}, model {_shape(expected[key])}"
        for key in set(given) & set(expected)
        if not isinstance(given[key], Tensor) or given[key].shape != expected[key].shape
    )
    if missing or unexpected or mismatched:
        parts = [f"{source} does not fit {type(module).__name__}:"]
        for title, keys in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", mismatched)):
            if keys:
                parts.append(f"  {len(keys)} {title} key(s):\n    " + "\n    ".join(keys))
        raise CheckpointError("\n".join(parts))
    module.load_state_dict(dict(given), strict=True)
