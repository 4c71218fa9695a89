"""Reading official checkpoints safely and loading them strictly.

Official checkpoints are pickles: fairseq ones (AV-HuBERT) hold ``argparse.Namespace`` and
omegaconf config objects, Lightning ones hold hyper-parameters, openai-whisper ones a
``dims`` dict. Unpickling them normally imports (and may execute) whatever classes they
name, and fails when fairseq is not installed. :func:`load_checkpoint` reads them with
PyTorch's own ``torch.load(weights_only=True)`` unpickler: tensors, storages and plain
containers are rebuilt, and every other class the file names (found by reading the pickle
without running it) is registered, through the public ``torch.serialization.safe_globals``,
as an empty :class:`SkippedObject` stand-in that keeps none of the pickled data and runs no
code. Globals of ``os``/``sys`` are refused outright by PyTorch. Zip checkpoints whose
unknown objects are dict or list subclasses (PyTorch's unpickler cannot fill a stand-in)
are read by :class:`RestrictedUnpickler`, which resolves only the globals PyTorch accepts in
that file and turns the rest into the same stand-ins. TorchScript archives hold
code, so they are refused unless the caller allows them (:func:`torchscript_allowed`, the
``allow_torchscript`` backbone option). A corrupt, truncated or unreadable file raises a
one-line :class:`CheckpointError` naming it.

:func:`load_state_dict_strict` loads weights into a module and, when anything does not
fit, raises :class:`CheckpointError` listing every missing, unexpected and mis-shaped key
(the official loaders of several backbones skip mismatches silently).
"""

from __future__ import annotations

import pickle
import pickletools
import types
import zipfile

# The Python 2 -> 3 names of pickled globals (``__builtin__`` -> ``builtins``, ...) that
# unpicklers resolve: no public module exposes these tables, and pickle applies them only
# inside Unpickler.find_class, which also imports the module, the very thing a scan before
# unpickling must not do. They have not changed since Python 3.0, and a stale entry could
# only get a file refused (torch's weights_only unpickler still checks every global).
from _compat_pickle import IMPORT_MAPPING, NAME_MAPPING
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from contextvars import ContextVar
from functools import cache
from pathlib import Path
from typing import IO, Any

import torch
from torch import Tensor, nn

from vapdata.errors import InputError

__all__ = [
    "CheckpointError",
    "SkippedObject",
    "load_checkpoint",
    "load_state_dict_strict",
    "sub_state_dict",
    "torchscript_allowed",
]

# torch's legacy (non-zip) format: a pickled magic number, then protocol and sys-info pickles
# before the object's pickle (the magic one is checked as bytes, the other three are scanned)
_LEGACY_MAGIC = pickle.dumps(torch.serialization.MAGIC_NUMBER, protocol=2)
_LEGACY_HEADER_PICKLES = 3
# modules whose globals torch's weights_only unpickler refuses outright
PYTORCH_BLOCKED_MODULES = ("os", "posix", "nt", "sys")
_TORCHSCRIPT_ALLOWED: ContextVar[bool] = ContextVar("torchscript_allowed", default=False)


class CheckpointError(InputError, ValueError):
    """A checkpoint cannot be read, or does not fit the module it is loaded into (the message says why)."""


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
def _skipped_class(qualname: str) -> type[SkippedObject]:
    return type(qualname.rsplit(".", 1)[-1], (SkippedObject,), {"qualname": qualname})


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only the globals in ``allowed``; others become SkippedObject."""

    allowed: frozenset[str] = frozenset()

    def find_class(self, module: str, name: str) -> Any:
        qualname = _python3_name(module, name)
        return super().find_class(module, name) if qualname in self.allowed else _skipped_class(qualname)


def _restricted_pickle_module(allowed: frozenset[str]) -> types.ModuleType:
    """A stand-in for the ``pickle`` module that ``torch.load`` accepts as ``pickle_module``."""
    unpickler = type("FileUnpickler", (RestrictedUnpickler,), {"allowed": allowed})
    module = types.ModuleType("restricted_pickle")
    module.Unpickler = unpickler
    module.load = lambda file, **kwargs: unpickler(file, **kwargs).load()
    return module


@contextmanager
def torchscript_allowed(allowed: bool = True) -> Iterator[None]:
    """Let :func:`load_checkpoint` read TorchScript archives inside this block (they hold code)."""
    token = _TORCHSCRIPT_ALLOWED.set(allowed)
    try:
        yield
    finally:
        _TORCHSCRIPT_ALLOWED.reset(token)


def load_checkpoint(path: str | Path) -> Any:
    """Read a checkpoint on the CPU without importing or running anything it names.

    ``.safetensors`` files are read with safetensors; pickles (zip and legacy formats) with
    ``torch.load(weights_only=True)``, unknown classes becoming :class:`SkippedObject`;
    TorchScript archives only inside :func:`torchscript_allowed` (their state dict).
    Raises :class:`CheckpointError` naming the file when it cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        if path.suffix == ".safetensors":
            return _load_safetensors(path)
        is_zip = zipfile.is_zipfile(path)
        if is_zip and _is_torchscript(path):
            return _load_torchscript(path)
        return _load_pickle(path, is_zip)
    except CheckpointError:
        raise
    except pickle.UnpicklingError as error:
        raise CheckpointError(
            f"{path}: refused to unpickle it ({_unpickling_reason(error)}); use a checkpoint "
            "from the official source"
        ) from None
    except Exception as error:  # torch, zipfile and safetensors raise many types for bad bytes
        raise CheckpointError(
            f"{path}: corrupt or not a checkpoint ({type(error).__name__}: {_first_line(error)}); "
            "download it again"
        ) from None


def _first_line(error: BaseException) -> str:
    return (str(error).strip().splitlines() or [""])[0]


def _unpickling_reason(error: pickle.UnpicklingError) -> str:
    """The specific part of a ``weights_only`` refusal, without PyTorch's generic advice."""
    text = str(error)
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text.split(marker, 1)[1]
    generic = ("Weights only load failed", "Check the documentation", "(1)", "(2)", "Please file an issue")
    lines = [line.strip() for line in text.splitlines()]
    specific = [line for line in lines if line and not line.startswith(generic)]
    return (specific or [_first_line(error)])[0]


def _load_safetensors(path: Path) -> dict[str, Tensor]:
    from safetensors.torch import load_file

    return load_file(str(path), device="cpu")


def _is_torchscript(path: Path) -> bool:
    """Whether the zip archive was written by ``torch.jit.save`` (it has ``constants.pkl``; torch.save's has not)."""
    with zipfile.ZipFile(path) as archive:
        return any(name.rsplit("/", 1)[-1] == "constants.pkl" for name in archive.namelist())


def _load_torchscript(path: Path) -> dict[str, Tensor]:
    if not _TORCHSCRIPT_ALLOWED.get():
        raise CheckpointError(
            f"{path}: is a TorchScript archive, which holds code; it is refused unless you trust "
            "it: set the backbone option allow_torchscript: true (--set "
            "backbone.options.allow_torchscript=true)"
        )
    return dict(torch.jit.load(str(path), map_location="cpu").state_dict())


def _load_pickle(path: Path, is_zip: bool) -> Any:
    """``torch.load(weights_only=True)`` with a stand-in for every global outside its allow-list.

    PyTorch's unpickler cannot fill a stand-in with dict or list items (a Lightning
    ``AttributeDict``); such zip checkpoints are read by :class:`RestrictedUnpickler`
    instead, which resolves only the globals PyTorch accepts in this file. Files naming
    ``os``/``sys`` globals are refused, never retried.
    """
    names = _zip_globals(path) if is_zip else _legacy_globals(path)
    # legacy files: PyTorch's own allowed globals take precedence over stand-ins
    unsafe = set(torch.serialization.get_unsafe_globals_in_checkpoint(path)) if is_zip else names
    try:
        with torch.serialization.safe_globals([(_skipped_class(name), name) for name in sorted(unsafe)]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        if not is_zip or any(name.split(".", 1)[0] in PYTORCH_BLOCKED_MODULES for name in names):
            raise
    restricted = _restricted_pickle_module(frozenset(names - unsafe))
    return torch.load(path, map_location="cpu", weights_only=False, pickle_module=restricted)


def _zip_globals(path: Path) -> set[str]:
    """Every ``GLOBAL`` of a zip checkpoint's ``data.pkl``, read statically (nothing is imported)."""
    with zipfile.ZipFile(path) as archive:
        pickles = [name for name in archive.namelist() if name.count("/") == 1 and name.endswith("/data.pkl")]
        if len(pickles) != 1:
            raise CheckpointError(f"{path}: a zip file but not a PyTorch checkpoint (no data.pkl); download it again")
        with archive.open(pickles[0]) as file:
            return _globals_in_pickles(file, 1)


def _legacy_globals(path: Path) -> set[str]:
    """Every ``GLOBAL`` of a legacy checkpoint's header and object pickles, read statically."""
    with open(path, "rb") as file:
        if file.read(len(_LEGACY_MAGIC)) != _LEGACY_MAGIC:
            raise CheckpointError(
                f"{path}: truncated, corrupt or not a PyTorch checkpoint (neither a complete zip "
                "archive nor the legacy header); download it again"
            )
        return _globals_in_pickles(file, _LEGACY_HEADER_PICKLES)


def _globals_in_pickles(file: IO[bytes], count: int) -> set[str]:
    names = set()
    for _ in range(count):
        for opcode, argument, _position in pickletools.genops(file):
            if opcode.name == "GLOBAL":
                names.add(_python3_name(*str(argument).split(" ", 1)))
    return names


def _python3_name(module: str, name: str) -> str:
    """The global as unpicklers resolve it: Python 2 names (``__builtin__.exec``) mapped as pickle does."""
    if (module, name) in NAME_MAPPING:
        module, name = NAME_MAPPING[module, name]
    return f"{IMPORT_MAPPING.get(module, module)}.{name}"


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


def _listed(title: str, keys: list[str]) -> str:
    return f"{len(keys)} {title} key(s): " + ", ".join(keys)


def load_state_dict_strict(
    module: nn.Module,
    state: Mapping[str, Any],
    *,
    source: str = "checkpoint",
    ignore: tuple[str, ...] = (),
) -> None:
    """Load ``state`` into ``module``; every key must match in name and shape.

    ``ignore`` lists key prefixes that the checkpoint may hold but the module does not use
    (heads only needed for pre-training, another modality, ...). Raises a one-line
    :class:`CheckpointError` naming ``source`` with every missing, unexpected and
    mis-shaped key.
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
    kinds = (("missing", missing), ("unexpected", unexpected), ("mis-shaped", mismatched))
    problems = [_listed(title, keys) for title, keys in kinds if keys]
    if problems:
        raise CheckpointError(
            f"{source} does not fit {type(module).__name__}: " + "; ".join(problems)
            + "; check that it is the checkpoint of this backbone and size"
        )
    module.load_state_dict(dict(given), strict=True)
