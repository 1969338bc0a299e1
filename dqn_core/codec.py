"""The checkpoint's compression, in one place: arrays as their .npy bytes streamed through
zstd (Arrow's streaming codec, level 1: ~2 GB/s each way on Breakout frames here; a full
1M-frame replay shrinks from 7 GB to well under 1 GB). Streamed both ways, so an array is
never held twice in memory: written from the array itself, read straight into its destination.
"""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

import numpy as np
import pyarrow as pa

SUFFIX = ".npy.zst"
_CODEC = "zstd"
_CHUNK_BYTES = 64 << 20


class CodecError(ValueError):
    """A stream that is not what its reader expects (its shape, dtype, layout or length)."""


def write_array(sink: BinaryIO, array: np.ndarray) -> None:
    """``array`` as a zstd stream of its .npy form into ``sink`` (any object with ``write``)."""
    with pa.CompressedOutputStream(pa.PythonFile(sink, mode="w"), _CODEC) as z:
        np.lib.format.write_array(z, np.ascontiguousarray(array), allow_pickle=False)


def check_like(shape: tuple[int, ...], dtype: np.dtype, out: np.ndarray) -> None:
    """Raise :class:`CodecError` unless an array of ``shape`` and ``dtype`` fits ``out`` as is."""
    if tuple(shape) != out.shape or np.dtype(dtype) != out.dtype or not out.flags.c_contiguous:
        raise CodecError(
            f"holds {tuple(shape)} {np.dtype(dtype)}, but this run expects {out.shape} {out.dtype} "
            "(was the spec changed since it was written?)"
        )


def read_array(path: Path, out: np.ndarray | None = None) -> np.ndarray:
    """The array streamed in ``path``; with ``out`` decompressed straight into it (its shape
    and dtype must match, else :class:`CodecError` says what the stream holds)."""
    try:
        return _read(path, out)
    except (pa.ArrowException, OSError) as e:  # a truncated or garbled stream
        raise CodecError(f"is not a whole zstd stream ({e})") from e


def _read(path: Path, out: np.ndarray | None) -> np.ndarray:
    with pa.CompressedInputStream(pa.OSFile(str(path)), _CODEC) as z:
        version = np.lib.format.read_magic(z)
        read_header = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        shape, fortran_order, dtype = read_header(z)
        if fortran_order:
            raise CodecError("Fortran-ordered; this writer never does that")
        if out is None:
            out = np.empty(shape, dtype)
        check_like(shape, dtype, out)
        flat = memoryview(out.reshape(-1).view(np.uint8))
        pos = 0
        while pos < len(flat):
            n = z.readinto(flat[pos : pos + _CHUNK_BYTES])
            if n == 0:
                raise CodecError(f"ends after {pos} of {len(flat)} bytes")
            pos += n
    return out
