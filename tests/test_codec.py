"""The checkpoint's array streams: round trip, straight into a destination, and every way a
stream can be wrong said as a CodecError."""

import numpy as np
import pytest

from dqn_core import codec

pytestmark = pytest.mark.unit


def _write(path, array):
    with open(path, "wb") as f:
        codec.write_array(f, array)


def test_round_trip_and_into_a_destination(tmp_path):
    a = np.arange(4 * 84 * 84, dtype=np.uint8).reshape(4, 84, 84)
    _write(tmp_path / "a.npy.zst", a)
    assert np.array_equal(codec.read_array(tmp_path / "a.npy.zst"), a)
    out = np.empty_like(a)
    assert codec.read_array(tmp_path / "a.npy.zst", out) is out and np.array_equal(out, a)


def test_a_destination_of_another_shape_is_named(tmp_path):
    _write(tmp_path / "a.npy.zst", np.zeros((4, 3), np.uint8))
    with pytest.raises(codec.CodecError, match=r"holds \(4, 3\) uint8, but this run expects \(5, 3\) uint8"):
        codec.read_array(tmp_path / "a.npy.zst", np.empty((5, 3), np.uint8))


def test_a_truncated_stream_is_a_codec_error(tmp_path):
    _write(tmp_path / "a.npy.zst", np.random.default_rng(0).integers(0, 255, 100_000).astype(np.uint8))
    data = (tmp_path / "a.npy.zst").read_bytes()
    (tmp_path / "a.npy.zst").write_bytes(data[: len(data) // 2])
    with pytest.raises(codec.CodecError):
        codec.read_array(tmp_path / "a.npy.zst")
