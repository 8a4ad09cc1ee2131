"""Whether a finished stage's outputs are still the ones it wrote: the sizes and SHA-256s its manifest lists
(`manifests/<stage>.json`, written by jobs/runner.py). The runner asks before it skips a stage; the readers
that work outside a run (export) ask before they read.

    verified_sha256(path)           a file's SHA-256, hashed once per process while it is unchanged on disk
    changed_output(run, manifest)   the first output that is missing or not what the stage wrote, or None
"""

from __future__ import annotations

import json
from pathlib import Path

from ghost_pipe.io.atomic import sha256_file
from ghost_pipe.io.run_folder import manifest_file

_VERIFIED: dict[tuple[str, int, int, int], str] = {}


def verified_sha256(path: Path) -> str:
    """A file's SHA-256, hashed once per process while its size, mtime and inode stay the same (a `run` asks
    for each output several times: the plan, then each stage's check)."""
    st = path.stat()
    ident = (str(path), st.st_size, st.st_mtime_ns, st.st_ino)
    if ident not in _VERIFIED:
        _VERIFIED[ident] = sha256_file(path)
    return _VERIFIED[ident]


def changed_output(run_dir: Path, manifest: dict) -> str | None:
    """Why the manifest's outputs are not intact ("output X is missing or changed", "output X changed (its
    SHA-256 ...)"), or None when every one is there with its size and, where listed, its SHA-256."""
    for rel, entry in manifest.get("outputs", {}).items():
        path = Path(run_dir) / rel
        if not path.is_file() or path.stat().st_size != entry["size"]:
            return f"output {rel} is missing or changed"
        if "sha256" in entry and verified_sha256(path) != entry["sha256"]:
            # Rewritten at the same size (a disk error, a hand edit): the size alone says nothing.
            return f"output {rel} changed (its SHA-256 is not the one the stage wrote)"
    return None


def read_manifest(run_dir: Path, stage: str) -> dict | None:
    try:
        return json.loads((Path(run_dir) / manifest_file(stage)).read_text())
    except (OSError, ValueError):
        return None
