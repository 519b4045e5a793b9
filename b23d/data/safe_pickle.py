"""Pickle I/O for dataset metadata that never runs code from the file.

2D3D-MATR ships its pair lists as pickles, and a pickle can call any importable function while it
loads. :func:`safe_load_pickle` resolves globals from a fixed allow-list only: plain containers,
numbers and strings, NumPy arrays, dtypes and scalars, and ``collections.OrderedDict``. Everything
else is refused before it is imported, so a poisoned file fails with an error instead of executing.
"""

from __future__ import annotations

import _compat_pickle
import collections
import io
import os
import pickle
from pathlib import Path
from typing import Any

from b23d.fileio import atomic_write_bytes


class UnsafePickleError(pickle.UnpicklingError, ValueError):
    """A pickle asked for a global outside the allow-list (or could not be read at all)."""


_BUILTINS = {
    "dict": dict,
    "list": list,
    "tuple": tuple,
    "set": set,
    "frozenset": frozenset,
    "str": str,
    "bytes": bytes,
    "bytearray": bytearray,
    "int": int,
    "float": float,
    "complex": complex,
    "bool": bool,
}

# Only what ndarray / dtype / scalar pickles reference, under both NumPy 1 (`numpy.core`) and
# NumPy 2 (`numpy._core`) module names. `_codecs.encode` appears in protocol-2 pickles of bytes.
_NUMPY_NAMES = {
    ("multiarray", "_reconstruct"),
    ("multiarray", "scalar"),
    ("numeric", "_frombuffer"),
}


def _numpy_global(module: str, name: str) -> Any | None:
    import numpy as np

    if module == "numpy" and name in ("ndarray", "dtype"):
        return getattr(np, name)
    for prefix in ("numpy._core.", "numpy.core."):
        if module.startswith(prefix) and (module[len(prefix) :], name) in _NUMPY_NAMES:
            submodule = module[len(prefix) :]
            core = getattr(np, "_core", None) or np.core  # NumPy 2 renamed core -> _core
            return getattr(getattr(core, submodule), name)
    return None


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, path: Path) -> None:
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _compat_pickle.NAME_MAPPING:  # Python 2 pickles
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if module == "builtins" and name in _BUILTINS:
            return _BUILTINS[name]
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "_codecs" and name == "encode":
            import codecs

            return codecs.encode
        found = _numpy_global(module, name)
        if found is not None:
            return found
        raise UnsafePickleError(
            f"{self._path}: refusing to load global '{module}.{name}' "
            "(metadata pickles may hold only containers, numbers, strings and NumPy arrays)"
        )


def safe_load_pickle(path: str | os.PathLike[str]) -> Any:
    """Load a pickle whose globals are limited to metadata types; raise a one-line error otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with open(path, "rb") as file:
        try:
            return _RestrictedUnpickler(file, path).load()
        except UnsafePickleError:
            raise
        except Exception as error:  # truncated or not a pickle at all
            raise UnsafePickleError(
                f"{path}: not a readable pickle ({type(error).__name__}: {error})"
            ) from None


def safe_dump_pickle(obj: Any, path: str | os.PathLike[str], protocol: int = 4) -> None:
    """Write ``obj`` atomically (temp file in the same folder, then ``os.replace``).

    Protocol 4 by default: readable by every Python 3.8+ and by the reference code.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, pickle.dumps(obj, protocol=protocol))
