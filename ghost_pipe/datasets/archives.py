"""Extracting a benchmark's image archive once, where it can be written, without trusting half an extraction.

Long3D ships each scene's frames as `images.7z` (GHOST's name; InfiniteVGGT's README says `image.7z`),
extracting to `images/scan_images/`. The archive is extracted (py7zr, the optional extra `ghost-pipe[long3d]`):

- into the scene folder itself, beside the archive, as GHOST's loader does, when that folder is writable;
- else into a cache, `$GHOST_PIPE_CACHE/long3d/<scene>-<archive size>` (default `~/.cache/ghost-pipe`), so a
  read-only dataset mount still works;

into a temporary folder first, renamed when complete, with a record of the archive's size and mtime beside
it: a killed extraction leaves only a temporary folder (removed on the next try), and a replaced archive is
extracted again into the cache (a folder found beside the archive, ours or extracted by hand, is used as it
is). Two processes extracting at once take turns (a file lock). A truncated or corrupt archive is a
DatasetError saying so.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from ghost_pipe.datasets.frame import DatasetError

RECORD = ".extracted.json"
INSTALL_HINT = "pip install 'ghost-pipe[long3d]' (py7zr)"


def cache_root() -> Path:
    return Path(os.environ.get("GHOST_PIPE_CACHE") or Path.home() / ".cache" / "ghost-pipe")


def _identity(archive: Path) -> dict:
    st = archive.stat()
    return {"archive": str(archive), "size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _writable(folder: Path) -> bool:
    return os.access(folder, os.W_OK | os.X_OK)


def extracted_folder(archive: Path, inner: str, scene_name: str) -> Path | None:
    """Where an earlier extraction of `archive` put `inner` (a relative folder), if it is complete."""
    for base in (archive.parent, cache_root() / "long3d" / f"{scene_name}-{archive.stat().st_size}"):
        record = base / inner / RECORD
        try:
            if json.loads(record.read_text()) == _identity(archive):
                return base / inner
        except (OSError, ValueError):
            continue
    return None


def extract_once(archive: Path, inner: str, scene_name: str) -> Path:
    """`inner` (e.g. "images/scan_images") of `archive`, extracted if it was not already; returns its folder."""
    done = extracted_folder(archive, inner, scene_name)
    if done is not None:
        return done
    try:
        import py7zr
    except ImportError:
        raise DatasetError(archive, f"reading a .7z archive needs py7zr: {INSTALL_HINT}; or extract it by hand "
                                    f"(7z x {archive.name}) so that {inner}/ exists beside it") from None
    base = archive.parent if _writable(archive.parent) else cache_root() / "long3d" / f"{scene_name}-{archive.stat().st_size}"
    base.mkdir(parents=True, exist_ok=True)
    import fcntl
    with open(base / ".extract.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)          # another process extracting the same archive: wait for it
        done = extracted_folder(archive, inner, scene_name)
        if done is not None:
            return done
        return _extract(py7zr, archive, inner, base)


def _extract(py7zr, archive: Path, inner: str, base: Path) -> Path:
    tmp = base / f".extract.tmp-{os.getpid()}"
    for stale in base.glob(".extract.tmp-*"):     # left by a killed extraction (never a live one: the lock)
        shutil.rmtree(stale, ignore_errors=True)
    try:
        with py7zr.SevenZipFile(archive, mode="r") as z:
            z.extractall(path=tmp)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if exc.errno is not None:
            raise                             # the disk (full, read-only): the runner's one-line error
        raise DatasetError(archive, f"cannot be extracted ({exc}): truncated or corrupt? download it again") from None
    except Exception as exc:  # noqa: BLE001 - py7zr raises its own classes, lzma's and EOFError for a bad file
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(archive, f"cannot be extracted ({type(exc).__name__}: {exc}): truncated or corrupt? "
                                    "download it again") from None
    source = tmp / inner
    if not source.is_dir():
        found = sorted(str(p.relative_to(tmp)) for p in tmp.iterdir())[:5]
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(archive, f"holds no {inner}/ (top level: {', '.join(found) or 'nothing'})")
    (source / RECORD).write_text(json.dumps(_identity(archive)))
    target = base / inner
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists():
        shutil.rmtree(target)                 # an extraction of a replaced archive
    os.replace(source, target)
    shutil.rmtree(tmp, ignore_errors=True)
    return target
