"""Read a PyTorch state_dict into numpy arrays without importing torch.

Two on-disk formats exist and both occur in the packages we convert:

* the zip format (torch >= 1.6): ``<root>/data.pkl`` holds the pickled dict, and each tensor
  storage is a separate record ``<root>/data/<key>`` with the raw little-endian bytes;
* the legacy format: several pickles back to back (magic number, protocol version, system info,
  the dict itself, the list of storage keys), followed by each storage as an int64 element count
  and its raw bytes.

The pickle is read with an Unpickler whose ``find_class`` only admits the handful of globals that
a plain state_dict needs (``collections.OrderedDict``, ``torch._utils._rebuild_tensor_v2`` and the
typed storage classes).  Anything else -- in particular arbitrary callables -- is refused, so a
hostile file cannot run code here.  Tensors are rebuilt as numpy arrays honouring the stored
offset, shape and strides.
"""

from __future__ import annotations

import collections
import io
import pickle
import struct
import zipfile
from typing import BinaryIO

import numpy as np

# Magic number written first by torch's legacy serializer.
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C

# Storage classes a state_dict may reference, mapped to the numpy dtype of their elements.
_STORAGE_DTYPES = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
}


class StateDictError(ValueError):
    """The file is not a state_dict this reader understands (or tries to smuggle code)."""


class _StorageType:
    """Stand-in for ``torch.FloatStorage`` & co.: only remembers the element dtype."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]


class _Storage:
    """A tensor storage whose bytes arrive later (legacy format) or are read lazily (zip)."""

    def __init__(self, dtype: np.dtype, numel: int):
        self.dtype = dtype
        self.numel = numel
        self.data: np.ndarray | None = None

    def fill(self, raw: bytes) -> None:
        expected = self.numel * self.dtype.itemsize
        if len(raw) < expected:
            raise StateDictError(f"storage too short: {len(raw)} bytes, expected {expected}")
        self.data = np.frombuffer(raw, dtype=self.dtype, count=self.numel)


class _PendingTensor:
    """What ``_rebuild_tensor_v2`` returns; turned into an ndarray once storages are filled."""

    def __init__(self, storage: _Storage, offset: int, size: tuple, stride: tuple):
        self.storage = storage
        self.offset = offset
        self.size = tuple(size)
        self.stride = tuple(stride)

    def materialize(self) -> np.ndarray:
        data = self.storage.data
        if data is None:
            raise StateDictError("tensor refers to a storage that was never written")
        if not self.size:
            return np.array(data[self.offset], dtype=data.dtype)
        span = self.offset + sum((n - 1) * s for n, s in zip(self.size, self.stride)) + 1
        if any(n == 0 for n in self.size):
            return np.zeros(self.size, dtype=data.dtype)
        if span > data.size:
            raise StateDictError("tensor view runs past the end of its storage")
        item = data.dtype.itemsize
        view = np.lib.stride_tricks.as_strided(
            data[self.offset :],
            shape=self.size,
            strides=tuple(s * item for s in self.stride),
            writeable=False,
        )
        return np.ascontiguousarray(view)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, hooks=None, *_):
    if not isinstance(storage, _Storage):
        raise StateDictError("_rebuild_tensor_v2 called without a storage")
    return _PendingTensor(storage, storage_offset, size, stride)


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that can build a state_dict and nothing else."""

    def __init__(self, file: BinaryIO, load_storage):
        super().__init__(file)
        self._load_storage = load_storage
        self.storages: dict[str, _Storage] = {}

    def find_class(self, module: str, name: str):
        if (module, name) == ("collections", "OrderedDict"):
            return collections.OrderedDict
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor_v2
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise StateDictError(f"refusing to load global {module}.{name} from a state_dict")

    def persistent_load(self, pid):
        # ('storage', storage_type, key, location, numel[, view_metadata])
        if not isinstance(pid, tuple) or len(pid) < 5 or pid[0] != "storage":
            raise StateDictError(f"unexpected persistent id {pid!r}")
        storage_type, key, numel = pid[1], str(pid[2]), int(pid[4])
        if not isinstance(storage_type, _StorageType):
            raise StateDictError("persistent id without a known storage type")
        if len(pid) > 5 and pid[5] is not None:
            raise StateDictError("storage views (legacy view_metadata) are not supported")
        storage = self.storages.get(key)
        if storage is None:
            storage = _Storage(storage_type.dtype, numel)
            self.storages[key] = storage
            self._load_storage(key, storage)
        return storage


def _materialize(obj):
    """Replace pending tensors by arrays, keeping the dict structure and order."""
    if isinstance(obj, _PendingTensor):
        return obj.materialize()
    if isinstance(obj, dict):
        return collections.OrderedDict((k, _materialize(v)) for k, v in obj.items())
    if isinstance(obj, (list, tuple)):
        return type(obj)(_materialize(v) for v in obj)
    return obj


def _load_zip(path: str) -> dict:
    with zipfile.ZipFile(path) as archive:
        pickles = [n for n in archive.namelist() if n.endswith("/data.pkl")]
        if len(pickles) != 1:
            raise StateDictError(f"{path}: expected one data.pkl in the archive, found {len(pickles)}")
        root = pickles[0][: -len("data.pkl")]

        def load_storage(key: str, storage: _Storage) -> None:
            storage.fill(archive.read(f"{root}data/{key}"))

        unpickler = _RestrictedUnpickler(io.BytesIO(archive.read(pickles[0])), load_storage)
        return _materialize(unpickler.load())


def _load_legacy(path: str) -> dict:
    with open(path, "rb") as f:

        def plain_load():
            return _RestrictedUnpickler(f, lambda key, storage: None).load()

        if plain_load() != _LEGACY_MAGIC:
            raise StateDictError(f"{path}: not a torch file (bad magic number)")
        plain_load()  # protocol version
        sys_info = plain_load()
        if isinstance(sys_info, dict) and not sys_info.get("little_endian", True):
            raise StateDictError(f"{path}: big-endian files are not supported")
        unpickler = _RestrictedUnpickler(f, lambda key, storage: None)
        state = unpickler.load()
        keys = plain_load()
        for key in keys:
            storage = unpickler.storages.get(str(key))
            if storage is None:
                raise StateDictError(f"{path}: data for unknown storage {key}")
            (numel,) = struct.unpack("<q", f.read(8))
            if numel != storage.numel:
                raise StateDictError(f"{path}: storage {key} has {numel} elements, expected {storage.numel}")
            storage.fill(f.read(numel * storage.dtype.itemsize))
        return _materialize(state)


def load_state_dict(path: str) -> "collections.OrderedDict[str, np.ndarray]":
    """Load a torch state_dict file as an ordered mapping from parameter name to numpy array."""
    state = _load_zip(path) if zipfile.is_zipfile(path) else _load_legacy(path)
    if not isinstance(state, dict):
        raise StateDictError(f"{path}: top-level object is {type(state).__name__}, not a dict")
    for name, value in state.items():
        if not isinstance(value, np.ndarray):
            raise StateDictError(f"{path}: entry {name!r} is not a tensor")
    return state
