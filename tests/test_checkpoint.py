import json

import numpy as np
import pytest
import torch

from dqn_core import checkpoint as ck

pytestmark = pytest.mark.unit


def write(root, step, replay=True):
    arrays = {"obs": np.arange(10, dtype=np.uint8)}
    if replay:
        arrays["replay/frames"] = np.full((5, 3), step % 251, np.uint8)
    return ck.write_checkpoint(
        root / f"step-{step:010d}",
        step,
        {"model": {"w": torch.full((3,), float(step))}},
        arrays,
        {"step": step},
    )


def test_round_trip_without_pickle(tmp_path):
    c = write(tmp_path, 100)
    v = ck.verify(c.path)
    assert v.step == 100 and v.has_replay
    assert torch.equal(ck.load_torch(v, "model")["w"], torch.full((3,), 100.0))
    assert torch.load(c.path / "model.pt", weights_only=True)["w"].shape == (3,)
    np.testing.assert_array_equal(ck.load_array(v, "replay/frames"), np.full((5, 3), 100, np.uint8))
    assert ck.load_state(v) == {"step": 100}
    manifest = json.loads((c.path / "manifest.json").read_text())
    assert set(manifest["files"]) == {"model.pt", "obs.npy.zst", "replay/frames.npy.zst", "state.json"}


def test_corrupt_or_uncommitted_newest_is_skipped(tmp_path, caplog):
    write(tmp_path, 100)
    newest = write(tmp_path, 200)
    raw = bytearray((newest.path / "model.pt").read_bytes())
    raw[-1] ^= 0xFF  # flip bits
    (newest.path / "model.pt").write_bytes(bytes(raw))
    (tmp_path / "step-0000000300").mkdir()  # a folder with no manifest: never committed
    (tmp_path / ".tmp-step-0000000400-1").mkdir()  # a write in progress
    got = ck.latest_verified(tmp_path, need_replay=True)
    assert got is not None and got.step == 100
    assert "fails its sha256 check" in caplog.text and "no manifest" in caplog.text
    with pytest.raises(ck.CheckpointError):
        ck.verify(newest.path)
    ck.clean_temporaries(tmp_path)
    assert not (tmp_path / ".tmp-step-0000000400-1").exists()


def test_truncated_file_is_caught_without_hashing(tmp_path):
    c = write(tmp_path, 100)
    path = c.path / "replay" / "frames.npy.zst"
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(ck.CheckpointError, match="bytes"):
        ck.verify(c.path, deep=False)


def test_prune_keeps_weights_everywhere_and_replay_in_newest(tmp_path):
    for step in (100, 200, 300):
        write(tmp_path, step)
    ck.prune_replays(tmp_path, keep_last=1)
    dirs = ck.committed_dirs(tmp_path)
    assert [ck.verify(d).has_replay for d in dirs] == [True, False, False]
    assert all((d / "model.pt").exists() for d in dirs)
    assert not (dirs[-1] / "replay").exists()
    assert ck.latest_verified(tmp_path, need_replay=False).step == 300


def test_failed_write_leaves_previous_checkpoint_and_no_folder(tmp_path):
    write(tmp_path, 100)

    class Boom:
        def __reduce__(self):
            raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        ck.write_checkpoint(tmp_path / "step-0000000200", 200, {"model": {"w": Boom()}}, {}, {})
    assert [d.name for d in ck.committed_dirs(tmp_path)] == ["step-0000000100"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
    assert ck.latest_verified(tmp_path, need_replay=True).step == 100


@pytest.mark.parametrize("kind", ["screens", "noise", "bool", "float"])
def test_compressed_arrays_round_trip_bit_exactly_in_place(tmp_path, kind):
    rng = np.random.default_rng(1)
    arrays = {
        "screens": np.repeat(rng.integers(0, 255, (3, 84, 84), dtype=np.uint8), 400, axis=0),
        "noise": rng.integers(0, 255, (300, 84, 84), dtype=np.uint8),  # does not compress
        "bool": rng.random(100_000) < 0.01,
        "float": rng.standard_normal(50_000).astype(np.float32),
    }
    arr = arrays[kind]
    c = ck.write_checkpoint(tmp_path / "step-0000000001", 1, {}, {"replay/x": arr}, {})
    v = ck.verify(c.path)
    out = np.zeros_like(arr)
    got = ck.load_array(v, "replay/x", out=out)
    assert got is out and out.dtype == arr.dtype and np.array_equal(out, arr)
    assert np.array_equal(ck.load_array(v, "replay/x"), arr)
    if kind == "screens":  # repeated screens shrink far below their raw size
        assert (c.path / "replay" / "x.npy.zst").stat().st_size < arr.nbytes / 20


def test_load_into_an_array_of_another_shape_is_refused(tmp_path):
    c = ck.write_checkpoint(tmp_path / "step-0000000001", 1, {}, {"replay/x": np.zeros((4, 3), np.uint8)}, {})
    with pytest.raises(ck.CheckpointError, match=r"holds \(4, 3\) uint8, but this run expects \(5, 3\)"):
        ck.load_array(ck.verify(c.path), "replay/x", out=np.zeros((5, 3), np.uint8))


def test_checkpoints_written_before_compression_still_load(tmp_path):
    c = ck.write_checkpoint(tmp_path / "step-0000000001", 1, {}, {}, {})
    old = np.arange(12, dtype=np.int64).reshape(3, 4)
    np.save(c.path / "position.npy", old)  # the old layout: a plain .npy listed in the manifest
    manifest = json.loads((c.path / "manifest.json").read_text())
    size = (c.path / "position.npy").stat().st_size
    manifest["files"]["position.npy"] = {"sha256": ck._sha256(c.path / "position.npy"), "bytes": size}
    (c.path / "manifest.json").write_text(json.dumps(manifest))
    v = ck.verify(c.path)
    assert np.array_equal(ck.load_array(v, "position"), old)
    out = np.zeros_like(old)
    assert np.array_equal(ck.load_array(v, "position", out=out), old) and np.array_equal(out, old)


def test_a_corrupt_replay_alone_keeps_its_checkpoints_weights(tmp_path, caplog):
    """The trainer's resume: no whole replay anywhere, so the newest whole weights; those of a
    checkpoint whose replay alone is corrupt are kept (its replay set aside), not lost with it."""
    write(tmp_path, 100, replay=False)  # an older one, its replay pruned
    newest = write(tmp_path, 200)
    frames = newest.path / "replay" / "frames.npy.zst"
    raw = bytearray(frames.read_bytes())
    raw[-1] ^= 0xFF  # the same size: only its sha256 tells
    frames.write_bytes(bytes(raw))
    assert ck.latest_verified(tmp_path, need_replay=True, set_aside=True) is None
    got = ck.latest_verified(tmp_path, need_replay=False, set_aside=True)
    assert got is not None and (got.step, got.has_replay) == (200, False)
    assert torch.equal(ck.load_torch(got, "model")["w"], torch.full((3,), 200.0))
    assert ck.verify(newest.path).has_replay is False  # whole again, as weights: evaluable
    (aside,) = tmp_path.glob("corrupt-replay-step-0000000200-*")
    assert (aside / "frames.npy.zst").read_bytes() == bytes(raw)  # kept for a look, never read
    assert "weights kept" in caplog.text
    # bad weights still set the whole checkpoint aside: the older weights are next
    model = newest.path / "model.pt"
    model.write_bytes(model.read_bytes()[:-1] + bytes([model.read_bytes()[-1] ^ 0xFF]))
    assert ck.latest_verified(tmp_path, need_replay=False, set_aside=True).step == 100
    assert len(list(tmp_path.glob("corrupt-step-0000000200-*"))) == 1
