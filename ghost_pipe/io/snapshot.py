"""Snapshots of the streaming state: tensors in safetensors, everything else in JSON, never a pickle.

    snapshots/snap-00003/
        tensors.safetensors   every torch.Tensor of the state dict
        values.json           the plain (JSON) values of the state dict, and the caller's metadata
        MANIFEST.json         format, index, metadata, and size + SHA-256 of the two files above

A snapshot is built in a hidden temporary folder, every file fsynced, then the folder is renamed into
place, so a snapshot under its final name is complete unless the disk lied; `read_snapshot` checks the
manifest, sizes and checksums anyway, and `latest_valid_snapshot` falls back to the previous snapshot when
the newest is torn or corrupt.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from ghost_pipe.io.atomic import fsync_dir, fsync_file, save_safetensors, sha256_file

FORMAT = "ghost-pipe-snapshot/1"
TENSORS = "tensors.safetensors"
VALUES = "values.json"
MANIFEST = "MANIFEST.json"
_NAME = re.compile(r"^snap-(\d{5,})$")


class SnapshotError(Exception):
    """A snapshot that cannot be used: missing file, wrong size or checksum, unreadable content."""


def snapshot_name(index: int) -> str:
    return f"snap-{index:05d}"


def _plain(value: Any, key: str) -> Any:
    """Check that a non-tensor value survives JSON unchanged (no tuples, sets or objects sneak in)."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise TypeError(f"state value {key!r} is {value}, which JSON cannot hold exactly")
        return value
    if isinstance(value, list):
        return [_plain(v, key) for v in value]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: _plain(v, key) for k, v in value.items()}
    raise TypeError(f"state value {key!r} has type {type(value).__name__}: snapshots hold tensors and "
                    "JSON values (int, float, str, bool, None, list, dict) only")


def _separate(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors: dict[str, torch.Tensor] = {}
    values: dict[str, Any] = {}
    seen: set[int] = set()
    for key, value in state.items():
        if isinstance(value, torch.Tensor):
            t = value.detach().to("cpu").contiguous()
            # safetensors refuses tensors that share storage; copy only those (KV buffers can be large).
            ptr = t.untyped_storage().data_ptr()
            if t.numel() and ptr in seen:
                t = t.clone()
            seen.add(ptr)
            tensors[key] = t
        else:
            values[key] = _plain(value, key)
    return tensors, values


def write_snapshot(root: str | Path, index: int, state: dict[str, Any], meta: dict[str, Any] | None = None,
                   *, name: str | None = None) -> Path:
    """Write `state` (flat dict: str -> tensor or JSON value) as snapshot `index` under `root` (folder `name`
    when given: a partial snapshot, which `list_snapshots` does not list)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    name = name or snapshot_name(index)
    final = root / name
    tmp = root / f".{name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    tensors, values = _separate(state)
    meta = dict(meta or {})
    save_safetensors(tensors, tmp / TENSORS, metadata={"format": FORMAT})
    (tmp / VALUES).write_text(json.dumps({"format": FORMAT, "values": values}, sort_keys=True))
    files = {}
    for name in (TENSORS, VALUES):
        fsync_file(tmp / name)
        files[name] = {"size": (tmp / name).stat().st_size, "sha256": sha256_file(tmp / name)}
    manifest = {"format": FORMAT, "index": index, "meta": meta, "files": files, "written_at": time.time()}
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    fsync_file(tmp / MANIFEST)
    fsync_dir(tmp)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    fsync_dir(root)
    return final


def read_manifest(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except FileNotFoundError:
        raise SnapshotError(f"{path.name}: no {MANIFEST}") from None
    except (OSError, ValueError) as exc:
        raise SnapshotError(f"{path.name}: unreadable {MANIFEST} ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise SnapshotError(f"{path.name}: not a {FORMAT} snapshot")
    return manifest


def read_snapshot(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(state dict, metadata) of a verified snapshot; SnapshotError if any check fails."""
    path = Path(path)
    manifest = read_manifest(path)
    for name, expected in manifest.get("files", {}).items():
        file = path / name
        if not file.is_file():
            raise SnapshotError(f"{path.name}/{name}: missing")
        size = file.stat().st_size
        if size != expected["size"]:
            raise SnapshotError(f"{path.name}/{name}: {size} bytes, manifest says {expected['size']} (truncated?)")
        if sha256_file(file) != expected["sha256"]:
            raise SnapshotError(f"{path.name}/{name}: SHA-256 does not match the manifest (corrupt)")
    if set(manifest.get("files", {})) != {TENSORS, VALUES}:
        raise SnapshotError(f"{path.name}: manifest lists {sorted(manifest.get('files', {}))}")
    try:
        tensors = load_file(str(path / TENSORS))
        values = json.loads((path / VALUES).read_text())["values"]
    except Exception as exc:  # noqa: BLE001 - any reader failure makes the snapshot unusable
        raise SnapshotError(f"{path.name}: unreadable content ({type(exc).__name__}: {exc})") from None
    overlap = set(tensors) & set(values)
    if overlap:
        raise SnapshotError(f"{path.name}: keys stored twice ({sorted(overlap)[:3]})")
    return {**values, **tensors}, manifest.get("meta", {})


def list_snapshots(root: str | Path) -> list[tuple[int, Path]]:
    """(index, path) of every snapshot folder under `root` (complete or not), oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = []
    for child in root.iterdir():
        match = _NAME.match(child.name)
        if match and child.is_dir():
            found.append((int(match.group(1)), child))
    return sorted(found)


def latest_valid_snapshot(
    root: str | Path,
    accept: Callable[[dict[str, Any]], str | None] | None = None,
    warn: Callable[[Path, str], None] | None = None,
) -> tuple[int, dict[str, Any], dict[str, Any]] | None:
    """The newest snapshot that verifies: (index, state dict, metadata), or None.

    `accept(meta)` may reject a sound snapshot by returning a reason (e.g. made with other parameters);
    `warn(path, reason)` hears about every snapshot skipped.
    """
    for index, path in reversed(list_snapshots(root)):
        try:
            state, meta = read_snapshot(path)
        except SnapshotError as exc:
            if warn:
                warn(path, str(exc))
            continue
        reason = accept(meta) if accept else None
        if reason:
            if warn:
                warn(path, reason)
            continue
        return index, state, meta
    return None


def prune_snapshots(root: str | Path, keep: int = 2, above: int | None = None) -> None:
    """Delete all but the newest `keep` snapshots, and every snapshot with index > `above`, and leftovers
    of interrupted writes."""
    root = Path(root)
    snaps = list_snapshots(root)
    if above is not None:
        for index, path in snaps:
            if index > above:
                shutil.rmtree(path, ignore_errors=True)
        snaps = [(i, p) for i, p in snaps if i <= above]
    for _, path in snaps[: max(len(snaps) - keep, 0)]:
        shutil.rmtree(path, ignore_errors=True)
    if root.is_dir():
        for child in root.iterdir():
            if child.name.startswith(".snap-") and ".tmp-" in child.name:
                shutil.rmtree(child, ignore_errors=True)
