"""Checkpoints that a crash can never leave half-written.

A checkpoint is a folder written under a temporary name (``.tmp-...``, which no reader takes),
each file fsynced, committed by ``manifest.json`` (sha256 and size of every file) written last,
then renamed to ``step-<10 digits>``. Readers take the newest folder whose manifest verifies.
Everything loads without pickle: torch files hold plain state dicts (``weights_only=True``),
arrays are .npy streamed through zstd (``.npy.zst``, :mod:`dqn_core.codec`), the rest is JSON.
Older checkpoints' plain ``.npy`` files still load.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dqn_core import codec
from dqn_core.run_folder import CHECKPOINT_PREFIX

if TYPE_CHECKING:
    import torch  # imported where used: status and submit read checkpoints without it (seconds)

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
# what a manifest of export_weights says: weights to evaluate, not a checkpoint to resume
WEIGHTS_EXPORT = "weights-export"
_TMP_PREFIX = ".tmp-"


class CheckpointError(Exception):
    """A checkpoint that is missing files or fails verification."""


@dataclass(frozen=True)
class Checkpoint:
    path: Path
    step: int
    has_replay: bool
    manifest: dict[str, Any]


class _HashingFile:
    """Write-through file wrapper that hashes what passes, so no file is read back to hash it."""

    def __init__(self, f: io.BufferedWriter) -> None:
        self._f = f
        self.sha = hashlib.sha256()
        self.nbytes = 0

    def write(self, data: bytes | memoryview) -> int:
        self.sha.update(data)
        self.nbytes += len(data)
        return self._f.write(data)

    def flush(self) -> None:
        self._f.flush()

    # the file-object protocol Arrow's PythonFile asks of a sink
    closed = False

    def writable(self) -> bool:
        return True

    def close(self) -> None:
        """The owner closes the real file (after fsync)."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_file(path: Path, payload: bytes | np.ndarray) -> dict[str, Any]:
    """Write bytes as they are, or an array as a zstd stream of its .npy form; either way the
    sha256 and size are of the bytes on disk."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as raw:
        f = _HashingFile(raw)
        if isinstance(payload, np.ndarray):
            codec.write_array(f, payload)  # type: ignore[arg-type]
        else:
            f.write(payload)
        raw.flush()
        os.fsync(raw.fileno())
    return {"sha256": f.sha.hexdigest(), "bytes": f.nbytes}


def _torch_bytes(obj: Any) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _write_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    """Write (or replace) a manifest atomically: temp file, fsync, rename, fsync the folder."""
    tmp = folder / f"{_TMP_PREFIX}{MANIFEST}"
    _write_file(tmp, json.dumps(manifest, indent=1, sort_keys=True).encode())
    os.replace(tmp, folder / MANIFEST)
    _fsync_dir(folder)


def write_checkpoint(
    final_dir: Path,
    step: int,
    torch_files: dict[str, Any],
    arrays: dict[str, np.ndarray],
    state: dict[str, Any],
) -> Checkpoint:
    """Write one checkpoint folder atomically and return it.

    ``torch_files``: name -> state dict (saved as ``<name>.pt``); ``arrays``: relative path ->
    array (saved as ``<path>.npy.zst``); ``state``: JSON-safe values (``state.json``).
    """
    parent = final_dir.parent
    parent.mkdir(parents=True, exist_ok=True)
    tmp = parent / f"{_TMP_PREFIX}{final_dir.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        files: dict[str, Any] = {}
        for name, obj in torch_files.items():
            files[f"{name}.pt"] = _write_file(tmp / f"{name}.pt", _torch_bytes(obj))
        for rel, arr in arrays.items():
            files[rel + codec.SUFFIX] = _write_file(tmp / (rel + codec.SUFFIX), arr)
        files["state.json"] = _write_file(tmp / "state.json", json.dumps(state).encode())
        has_replay = any(k.startswith("replay/") for k in files)
        manifest = {"format": FORMAT_VERSION, "step": step, "has_replay": has_replay, "files": files}
        for sub in {p.parent for p in tmp.rglob("*") if p.is_file()}:
            _fsync_dir(sub)
        _write_manifest(tmp, manifest)
        if final_dir.exists():  # an unverifiable leftover of an earlier attempt at this step
            quarantine(final_dir)
        os.rename(tmp, final_dir)
        _fsync_dir(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Checkpoint(final_dir, step, has_replay, manifest)


def export_weights(ckpt: Checkpoint, dest: Path) -> Checkpoint:
    """Copy a checkpoint's network weights and counters (``model.pt``, ``state.json``) to
    ``dest`` as a checkpoint of its own, manifest included: enough to evaluate it (``make
    analyze``) or load it in one's own loop, not to resume training (no optimizer, no replay)."""
    keep = ("model.pt", "state.json")
    if dest.resolve() == ckpt.path.resolve():
        raise ValueError(f"{dest}: the export would replace the checkpoint it copies")
    if (dest / MANIFEST).exists():
        old = read_manifest(dest)
        if old.get("kind") != WEIGHTS_EXPORT:
            raise ValueError(f"{dest} holds a training checkpoint: an export never replaces one")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f"{_TMP_PREFIX}{dest.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        for rel in keep:
            shutil.copyfile(ckpt.path / rel, tmp / rel)
            with open(tmp / rel, "rb+") as f:
                os.fsync(f.fileno())
        files = {rel: ckpt.manifest["files"][rel] for rel in keep}
        manifest = {
            "format": FORMAT_VERSION,
            "step": ckpt.step,
            "has_replay": False,
            "files": files,
            "kind": WEIGHTS_EXPORT,
        }
        _write_manifest(tmp, manifest)
        verify(tmp)  # the copies are the bytes the original manifest vouched for
        if dest.exists():
            shutil.rmtree(dest)  # an earlier export of this step (checked above)
        os.rename(tmp, dest)
        _fsync_dir(dest.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return Checkpoint(dest, ckpt.step, False, manifest)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()


def stat_signature(folder: Path) -> list[list[Any]]:
    """Every file of a checkpoint folder with its size, mtime, ctime and inode: a write to any
    of them (even one that restores size and mtime) changes the ctime, which no user sets. What
    status remembers of a checkpoint it hashed whole (``.verified.json``), and the evaluation of
    one that failed verification: a checkpoint rewritten since is another one."""
    out = []
    top = str(folder)
    for where, _, names in os.walk(top):  # os.walk, not pathlib: status reads a thousand of these
        rel = where[len(top) + 1 :]
        for name in names:
            st = os.stat(os.path.join(where, name))
            out.append([os.path.join(rel, name), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino])
    return sorted(out)


def read_manifest(folder: Path) -> dict[str, Any]:
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except FileNotFoundError as e:
        raise CheckpointError(f"{folder}: no manifest (never committed)") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{folder}: unreadable manifest ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_VERSION:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise CheckpointError(f"{folder}: manifest format {found!r} unknown")
    files = manifest.get("files")
    if (
        not isinstance(files, dict)
        or not isinstance(manifest.get("step"), int)
        or not isinstance(manifest.get("has_replay"), bool)
        or not all(isinstance(m, dict) and {"sha256", "bytes"} <= m.keys() for m in files.values())
    ):
        raise CheckpointError(f"{folder}: manifest lacks its step or its files' sizes and hashes")
    return manifest


# Files hashed even by a shallow verify: small, and read (submit's refusals, the resume's
# choice) before the fallback to an older checkpoint could decide on them.
ALWAYS_HASHED = frozenset({"state.json"})


def verify(folder: Path, deep: bool = True) -> Checkpoint:
    """Check every file the manifest lists (size, and sha256 when ``deep``; ``state.json``'s
    sha256 always)."""
    manifest = read_manifest(folder)
    _verify_files(folder, manifest["files"], deep)
    return Checkpoint(folder, int(manifest["step"]), bool(manifest["has_replay"]), manifest)


def _verify_files(folder: Path, files: dict[str, Any], deep: bool) -> None:
    for rel, meta in files.items():
        path = folder / rel
        try:  # a file may vanish while we read (a replay pruned by the trainer meanwhile)
            size = path.stat().st_size
            if size != meta["bytes"]:
                raise CheckpointError(f"{folder}: {rel} has {size} bytes, manifest says {meta['bytes']}")
            if (deep or rel in ALWAYS_HASHED) and _sha256(path) != meta["sha256"]:
                raise CheckpointError(f"{folder}: {rel} fails its sha256 check")
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            raise CheckpointError(f"{folder}: {rel} is missing") from None


def step_of_name(folder: Path) -> int | None:
    """The step a checkpoint folder's name says (``step-`` and 10 digits), else None."""
    digits = folder.name.removeprefix(CHECKPOINT_PREFIX)
    named = folder.name.startswith(CHECKPOINT_PREFIX) and len(digits) == 10
    return int(digits) if named and digits.isascii() and digits.isdigit() else None


def committed_dirs(checkpoints_dir: Path) -> list[Path]:
    """``step-<10 digits>`` folders, newest first (committed or not; verify before use). Any
    other folder (``step-old``, a ``step-...bak`` copy) is no checkpoint and never read."""
    if not checkpoints_dir.is_dir():
        return []
    dirs = [p for p in checkpoints_dir.iterdir() if p.is_dir() and step_of_name(p) is not None]
    return sorted(dirs, key=lambda p: p.name, reverse=True)


def latest_verified(
    checkpoints_dir: Path, need_replay: bool, deep: bool = True, set_aside: bool = False
) -> Checkpoint | None:
    """The newest checkpoint that verifies (and holds a replay when ``need_replay``); each one
    skipped on the way is reported, never silently used. ``deep=False`` checks sizes (and
    ``state.json``'s hash) only: for status and submit, where hashing a 7 GB replay would be wasted.
    ``set_aside``: each committed one (it has a manifest) that fails verification on the way is
    moved aside (:func:`quarantine`), on the schedule or not (a budget or a stop's checkpoint is
    never written again at its step): only for the holder of the run folder's lock."""
    for folder in committed_dirs(checkpoints_dir):
        try:
            ckpt = verify(folder, deep=deep)
        except CheckpointError as e:
            log.warning("skipping checkpoint: %s", e)
            if not (set_aside and (folder / MANIFEST).exists()):
                continue
            if set_aside_corrupt(folder) != WEIGHTS_KEPT:
                continue
            ckpt = verify(folder, deep=deep)  # its weights, verified: no replay now
        if need_replay and not ckpt.has_replay:
            continue
        return ckpt
    return None


def load_torch(ckpt: Checkpoint, name: str, device: torch.device | str = "cpu") -> Any:
    import torch

    return torch.load(ckpt.path / f"{name}.pt", map_location=device, weights_only=True)


def load_array(ckpt: Checkpoint, rel: str, out: np.ndarray | None = None) -> np.ndarray:
    """The array saved as ``rel``. With ``out`` it is decompressed straight into ``out`` (whose
    shape and dtype must match), so a 7 GB replay is never held twice."""
    try:
        if f"{rel}.npy" in ckpt.manifest["files"]:  # written before compression came in
            arr = np.load(ckpt.path / f"{rel}.npy", allow_pickle=False)
            if out is None:
                return arr
            codec.check_like(arr.shape, arr.dtype, out)
            out[...] = arr
            return out
        return codec.read_array(ckpt.path / (rel + codec.SUFFIX), out)
    except codec.CodecError as e:
        raise CheckpointError(f"{ckpt.path}: {rel} {e}") from e


def load_state(ckpt: Checkpoint) -> dict[str, Any]:
    """``state.json``, checked against the manifest's sha256 first: a corrupt one is a
    :class:`CheckpointError` (a checkpoint to skip), never a JSON or Unicode error."""
    path = ckpt.path / "state.json"
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{ckpt.path}: state.json is missing") from None
    meta = ckpt.manifest.get("files", {}).get("state.json")
    if meta is not None and hashlib.sha256(raw).hexdigest() != meta["sha256"]:
        raise CheckpointError(f"{ckpt.path}: state.json fails its sha256 check")
    try:
        state = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{ckpt.path}: state.json is unreadable ({e})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{ckpt.path}: state.json does not hold a JSON object")
    return state


def prune_replays(checkpoints_dir: Path, keep_last: int) -> None:
    """Drop the replay from all but the newest ``keep_last`` checkpoints that hold one *and
    verify* (sha256): a corrupt checkpoint keeps nothing alive in its place, so the replay a
    resume needs is pruned only once a newer one has proven whole. The manifest is rewritten
    first, so a crash in between leaves extra files, never a manifest that lists missing ones."""
    kept = 0
    for folder in committed_dirs(checkpoints_dir):
        try:
            manifest = read_manifest(folder)
        except CheckpointError:
            continue
        if not manifest["has_replay"]:
            continue
        if kept < keep_last:
            try:
                verify(folder)
            except CheckpointError as e:
                log.warning("a corrupt checkpoint does not count as a kept replay: %s", e)
                continue
            kept += 1
            continue
        _drop_replay_from_manifest(folder, manifest)
        shutil.rmtree(folder / "replay", ignore_errors=True)


def _drop_replay_from_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    """The manifest without the replay, rewritten before any replay file goes: a crash in
    between leaves extra files, never a manifest that lists missing ones."""
    manifest["files"] = {k: v for k, v in manifest["files"].items() if not k.startswith("replay/")}
    manifest["has_replay"] = False
    _write_manifest(folder, manifest)


WEIGHTS_KEPT = "its replay set aside, its weights kept (whole again, without a replay)"


def set_aside_corrupt(folder: Path) -> str:
    """A committed checkpoint that fails verification, out of the readers' way: its replay
    alone where only that is bad (:func:`_keep_weights_of`), else the whole folder
    (:func:`quarantine`). Says which."""
    if _keep_weights_of(folder):
        return WEIGHTS_KEPT
    return f"moved aside to {quarantine(folder).name}"


def _keep_weights_of(folder: Path) -> bool:
    """Where only a checkpoint's replay fails verification, keep the rest: its replay goes
    aside (``corrupt-replay-*``, never read) and its manifest stops listing it, so a resume
    starts from these weights (with an empty replay) and the analysis evaluates them, where
    setting the whole checkpoint aside lost up to one checkpoint interval of training."""
    try:
        manifest = read_manifest(folder)
        if not manifest["has_replay"]:
            return False
        weights = {k: v for k, v in manifest["files"].items() if not k.startswith("replay/")}
        _verify_files(folder, weights, deep=True)
    except CheckpointError:
        return False
    _drop_replay_from_manifest(folder, manifest)
    aside = folder.with_name(f"corrupt-replay-{folder.name}-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}")
    with contextlib.suppress(FileNotFoundError):
        os.rename(folder / "replay", aside)
    log.warning("%s: its replay fails verification: set aside (%s), weights kept", folder.name, aside.name)
    return True


def quarantine(folder: Path) -> Path:
    """Move a checkpoint folder that fails verification out of the readers' way (``corrupt-*``
    is never read) instead of deleting it: what it holds may still be worth a look."""
    dest = folder.with_name(f"corrupt-{folder.name}-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}")
    os.rename(folder, dest)
    log.warning("moved unverifiable %s aside to %s", folder.name, dest.name)
    return dest


def clean_temporaries(checkpoints_dir: Path) -> None:
    """Remove leftovers of checkpoint writes that never committed."""
    if not checkpoints_dir.is_dir():
        return
    for p in checkpoints_dir.iterdir():
        if p.name.startswith(_TMP_PREFIX):
            log.info("removing uncommitted leftover %s", p)
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        elif p.is_dir():
            (p / f"{_TMP_PREFIX}{MANIFEST}").unlink(missing_ok=True)
