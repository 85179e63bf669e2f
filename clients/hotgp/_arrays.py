"""Arrays on the wire: raw little-endian float64 bytes in C order plus a shape."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hotgp._proto import hotgp_pb2 as pb

F64 = np.dtype("<f8")


def as_f64(x: ArrayLike, name: str) -> NDArray[np.float64]:
    """``x`` as a float64 array; ValueError for anything that is not real numbers."""
    arr = np.asarray(x)
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.floating)
        or np.issubdtype(arr.dtype, np.integer)
        or arr.dtype == np.bool_
    ):
        raise ValueError(f"{name}: expected real numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


def encode(x: NDArray[np.float64]) -> pb.Array:
    """One ``Array`` message holding ``x`` bit-exactly."""
    data = np.ascontiguousarray(x, dtype=F64).tobytes()
    return pb.Array(data=data, shape=[int(s) for s in x.shape], dtype=pb.FLOAT64)


def decode(msg: pb.Array, name: str) -> NDArray[np.float64]:
    """The array in ``msg`` as a writable float64 numpy array; ValueError if malformed."""
    shape = tuple(int(s) for s in msg.shape)
    if msg.dtype != pb.FLOAT64:
        raise ValueError(f"{name}: dtype {pb.DType.Name(msg.dtype)} is not FLOAT64")
    expected = math.prod(shape) * F64.itemsize
    if len(msg.data) != expected:
        raise ValueError(f"{name}: {len(msg.data)} bytes for shape {shape} ({expected} expected)")
    return np.frombuffer(msg.data, dtype=F64).reshape(shape).copy()
