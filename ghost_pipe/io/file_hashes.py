"""SHA-256 of large files (checkpoints) remembered per machine, so that a 4.8 GB checkpoint is hashed once,
not by every `plan` and every new run folder (hashing it takes 10 s to a minute).

    user_cache.cache_dir()/file_hashes.json   {path: {size, mtime_ns, inode, sha256}}

A remembered digest is used only while the file's size, modification time and inode are the ones hashed: a
file rewritten in place or replaced is hashed again.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ghost_pipe.io.atomic import sha256_file
from ghost_pipe.io.user_cache import cache_dir

FILE = "file_hashes.json"
MAX_ENTRIES = 200


def _identity(path: Path) -> dict:
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "inode": st.st_ino}


def _read() -> dict:
    try:
        data = json.loads((cache_dir() / FILE).read_text(encoding="utf-8"))
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def known_sha256(path: str | Path) -> str | None:
    """The remembered digest of `path` if the file is unchanged since it was hashed, else None."""
    path = Path(path).resolve()
    entry = _read().get(str(path))
    if not isinstance(entry, dict):
        return None
    try:
        ident = _identity(path)
    except OSError:
        return None
    return entry.get("sha256") if all(entry.get(k) == v for k, v in ident.items()) else None


def sha256_remembered(path: str | Path) -> str:
    """The file's SHA-256: remembered, or computed now and remembered (best-effort) for the next time."""
    path = Path(path).resolve()
    known = known_sha256(path)
    if known:
        return known
    ident = _identity(path)
    digest = sha256_file(path)
    data = _read()
    data[str(path)] = {**ident, "sha256": digest}
    if len(data) > MAX_ENTRIES:
        data = dict(list(data.items())[-MAX_ENTRIES:])
    target = cache_dir() / FILE
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f"{FILE}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, sort_keys=True), encoding="utf-8")
        os.replace(tmp, target)
    except OSError:
        pass
    return digest
