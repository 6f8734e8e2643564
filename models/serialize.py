"""Lossless, pickle-free files for what a user learns: one ``.npz`` holding a JSON manifest and
the arrays it points at.

Format (version 1)
------------------
A NumPy ``.npz`` archive (a zip of ``.npy`` files, readable with
``numpy.load(path, allow_pickle=False)`` in any language that reads ``.npy``) with

- ``__manifest__``: a ``uint8`` array holding UTF-8 JSON
  ``{"format": "ignota", "version": 1, "kind": KIND, "root": TREE}``;
- ``a0``, ``a1``, ...: the arrays, each referenced once from ``TREE``.

``TREE`` is the saved object encoded as JSON: ``null``, booleans, integers, strings and finite
floats stand for themselves, lists for lists, and objects tag everything else::

    {"$tensor": 3, "dtype": "float64", "requires_grad": false}   torch tensor, array a3
    {"$ndarray": 4}                                              numpy array, array a4
    {"$float": "nan"}                                            non-finite float (nan, inf, -inf)
    {"$tuple": [...]}                                            tuple
    {"$dict": [[key, value], ...]}                               dict, any keys, in order
    {"$dataclass": "VBEMResult", "fields": {"posterior": ...}}  dataclass, every field by name
    {"$state": "FSCPopulation", "state": ...}                    a class with state_dict() and
                                                                 from_state_dict(), by its state

Loading never runs code from the file: arrays are read with ``allow_pickle=False`` and a
dataclass is rebuilt only when its name is one of the types the caller allows (each
``save``/``load`` pair passes its own short list). Tensors come back on the CPU with their dtype;
``bfloat16`` and other dtypes NumPy lacks are refused on saving.

:func:`tree_equal` compares two trees field by field (tensors by dtype, shape and value, NaN equal
to NaN): ``tree_equal(load(save(x)), x)`` is the round-trip property the tests check.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from ignota.models.atomic import atomic_path

__all__ = ["FORMAT", "VERSION", "save_tree", "load_tree", "encode", "decode", "tree_equal"]

FORMAT = "ignota"
VERSION = 1
#: Refuse manifests larger than this (bytes) and archives with more arrays than this.
MAX_MANIFEST_BYTES = 64 * 2**20
MAX_ARRAYS = 100_000

_TORCH_DTYPES = {str(d).removeprefix("torch."): d for d in (
    torch.float64, torch.float32, torch.float16, torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8,
    torch.bool, torch.complex64, torch.complex128)}


def _type_names(types: Mapping[str, type]) -> dict[type, str]:
    return {cls: name for name, cls in types.items()}


def encode(obj: Any, arrays: list[np.ndarray], types: Mapping[str, type]) -> Any:
    """``obj`` as a JSON-ready tree; its arrays are appended to ``arrays``. Raises ``TypeError``
    for anything outside the format (an object that is neither listed in ``types`` nor one of
    the builtin kinds above)."""
    names = _type_names(types)

    def enc(x: Any) -> Any:
        if x is None or isinstance(x, (bool, str)):
            return x
        if isinstance(x, int):
            return int(x)
        if isinstance(x, float):
            return x if math.isfinite(x) else {"$float": repr(x)}
        if isinstance(x, torch.Tensor):
            dtype = str(x.dtype).removeprefix("torch.")
            if dtype not in _TORCH_DTYPES:
                raise TypeError(f"cannot save a tensor of dtype {x.dtype}; convert it to one of {sorted(_TORCH_DTYPES)}")
            arrays.append(x.detach().cpu().resolve_conj().resolve_neg().numpy().copy())
            return {"$tensor": len(arrays) - 1, "dtype": dtype, "requires_grad": bool(x.requires_grad)}
        if isinstance(x, np.ndarray):
            if x.dtype.hasobject:
                raise TypeError("cannot save a numpy array of Python objects (that would need pickle)")
            arrays.append(np.ascontiguousarray(x))
            return {"$ndarray": len(arrays) - 1}
        if isinstance(x, np.generic):
            return enc(x.item())
        if isinstance(x, tuple):
            return {"$tuple": [enc(v) for v in x]}
        if isinstance(x, list):
            return [enc(v) for v in x]
        if isinstance(x, dict):
            return {"$dict": [[enc(k), enc(v)] for k, v in x.items()]}
        if type(x) in names and _has_state(type(x)):
            return {"$state": names[type(x)], "state": enc(x.state_dict())}
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            if type(x) not in names:
                raise TypeError(f"cannot save a {type(x).__name__}: the types this file may hold are "
                                f"{', '.join(sorted(types)) or 'none'}")
            return {"$dataclass": names[type(x)],
                    "fields": {f.name: enc(getattr(x, f.name)) for f in dataclasses.fields(x)}}
        raise TypeError(f"cannot save a {type(x).__name__} (not a tensor, array, number, string, list, tuple, "
                        f"dict or an allowed dataclass)")

    return enc(obj)


def decode(tree: Any, arrays: Mapping[str, np.ndarray], types: Mapping[str, type]) -> Any:
    """The inverse of :func:`encode`; ``arrays`` maps ``"a0"``, ``"a1"``, ... to arrays."""

    def array(i: Any) -> np.ndarray:
        key = f"a{i}" if isinstance(i, int) and not isinstance(i, bool) else None
        if key is None or key not in arrays:
            raise ValueError(f"the manifest refers to array {i!r}, which the file does not hold")
        return arrays[key]

    def dec(x: Any) -> Any:
        if x is None or isinstance(x, (bool, int, float, str)):
            return x
        if isinstance(x, list):
            return [dec(v) for v in x]
        if not isinstance(x, dict) or len(x) == 0:
            raise ValueError(f"unexpected entry in the manifest: {x!r:.80}")
        if "$tensor" in x:
            dtype = _TORCH_DTYPES.get(x.get("dtype"))
            if dtype is None:
                raise ValueError(f"unknown tensor dtype {x.get('dtype')!r} in the manifest")
            t = torch.from_numpy(np.array(array(x["$tensor"]))).to(dtype)
            return t.requires_grad_(True) if x.get("requires_grad") else t
        if "$ndarray" in x:
            return np.array(array(x["$ndarray"]))
        if "$float" in x:
            if x["$float"] not in ("nan", "inf", "-inf"):
                raise ValueError(f"bad non-finite float {x['$float']!r} in the manifest")
            return float(x["$float"])
        if "$tuple" in x:
            return tuple(dec(v) for v in x["$tuple"])
        if "$dict" in x:
            return {_hashable(dec(k)): dec(v) for k, v in x["$dict"]}
        if "$state" in x:
            cls = types.get(x["$state"])
            if cls is None or not _has_state(cls):
                raise ValueError(f"the file holds a {x['$state']!r}, which this loader does not read (it reads "
                                 f"{', '.join(sorted(types)) or 'nothing'})")
            return cls.from_state_dict(dec(x["state"]))
        if "$dataclass" in x:
            name = x["$dataclass"]
            cls = types.get(name)
            if cls is None:
                raise ValueError(f"the file holds a {name!r}, which this loader does not read (it reads "
                                 f"{', '.join(sorted(types)) or 'nothing'})")
            values = {k: dec(v) for k, v in x["fields"].items()}
            fields = {f.name: f for f in dataclasses.fields(cls)}
            unknown = sorted(set(values) - set(fields))
            if unknown:
                raise ValueError(f"the file's {name} has fields {unknown} that this version of {name} lacks")
            obj = cls(**{k: v for k, v in values.items() if fields[k].init})
            for k, v in values.items():
                if not fields[k].init:
                    object.__setattr__(obj, k, v)
            return obj
        raise ValueError(f"unexpected entry in the manifest: {x!r:.80}")

    return dec(tree)


def _has_state(cls: type) -> bool:
    return callable(getattr(cls, "state_dict", None)) and callable(getattr(cls, "from_state_dict", None))


def _hashable(key: Any) -> Any:
    if isinstance(key, list):
        return tuple(_hashable(k) for k in key)
    return key


def save_tree(path: str | os.PathLike, obj: Any, kind: str, types: Mapping[str, type] = {}) -> Path:
    """Write ``obj`` to ``path`` (an ``.npz`` file, written atomically) as a ``kind`` file.
    ``types`` names the dataclasses ``obj`` may contain."""
    arrays: list[np.ndarray] = []
    root = encode(obj, arrays, types)
    manifest = json.dumps({"format": FORMAT, "version": VERSION, "kind": kind, "root": root},
                          allow_nan=False).encode("utf-8")
    payload = {"__manifest__": np.frombuffer(manifest, dtype=np.uint8)}
    payload.update({f"a{i}": a for i, a in enumerate(arrays)})
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **payload)
    return Path(path)


def load_tree(path: str | os.PathLike, kind: str, types: Mapping[str, type] = {}) -> Any:
    """Read a file :func:`save_tree` wrote; raise ``ValueError`` naming the file when it is not an
    ignota file of this ``kind`` (or of a newer format version) or refers to a type not in
    ``types``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            names = list(archive.files)
            if "__manifest__" not in names:
                raise ValueError(f"{path}: not an ignota file (no __manifest__)")
            if len(names) > MAX_ARRAYS + 1:
                raise ValueError(f"{path}: {len(names) - 1} arrays, more than the {MAX_ARRAYS} allowed")
            raw = archive["__manifest__"]
            if raw.dtype != np.uint8 or raw.ndim != 1 or raw.size > MAX_MANIFEST_BYTES:
                raise ValueError(f"{path}: malformed manifest")
            manifest = json.loads(raw.tobytes().decode("utf-8"))
            if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
                raise ValueError(f"{path}: not an ignota file")
            if not isinstance(manifest.get("version"), int) or manifest["version"] > VERSION:
                raise ValueError(f"{path}: format version {manifest.get('version')!r}; this ignota reads up to {VERSION}")
            if manifest.get("kind") != kind:
                raise ValueError(f"{path}: holds a {manifest.get('kind')!r}, expected a {kind!r}")
            arrays = {name: archive[name] for name in names if name != "__manifest__"}
    except (zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError, EOFError) as error:
        raise ValueError(f"{path}: not a readable ignota file ({error})") from None
    except ValueError as error:
        message = str(error)
        if message.startswith(str(path)):
            raise
        raise ValueError(f"{path}: {message}") from None  # e.g. numpy refusing an object array
    try:
        return decode(manifest["root"], arrays, types)
    except (TypeError, KeyError) as error:
        raise ValueError(f"{path}: malformed manifest ({error})") from None
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def tree_equal(a: Any, b: Any) -> bool:
    """True when ``a`` and ``b`` are the same tree: same types, dataclasses equal field by field,
    tensors and arrays of the same dtype and shape equal element by element (NaN equals NaN),
    floats equal or both NaN, containers equal item by item, in order."""
    if type(a) is not type(b):
        return False
    if isinstance(a, torch.Tensor):
        return (a.dtype == b.dtype and a.shape == b.shape and a.requires_grad == b.requires_grad
                and bool(torch.equal(a.detach().cpu(), b.detach().cpu())
                         or (a.is_floating_point() and torch.allclose(a.detach().cpu(), b.detach().cpu(), rtol=0,
                                                                      atol=0, equal_nan=True))))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and bool(
            np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    if isinstance(a, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(tree_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return list(a) == list(b) and all(tree_equal(a[k], b[k]) for k in a)
    if _has_state(type(a)):
        return tree_equal(a.state_dict(), b.state_dict())
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return all(tree_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    return a == b

