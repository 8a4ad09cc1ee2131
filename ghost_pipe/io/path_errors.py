"""Output paths that cannot be made at all, as against a disk that is full or read-only (jobs/runner.py's
disk_error_message): a file where a folder must be, a name longer than the file system allows, a folder that
cannot exist there (under /proc), a folder where a file goes. One line: the path, the cause, what to do.

    PATH_ERRNOS                 the errnos this covers
    path_hint(errno, option)    what to do, naming the option that chose the path (--root, --out)
    path_error_message(exc)     `PATH: Not a directory; what to do`
"""

from __future__ import annotations

import errno

PATH_ERRNOS = (errno.ENOTDIR, errno.ENAMETOOLONG, errno.ENOENT, errno.EISDIR, errno.ELOOP)


def path_hint(code: int | None, option: str = "--root or --out") -> str:
    return {errno.ENOTDIR: f"a part of that path is a file, not a folder: choose another {option}",
            errno.ENAMETOOLONG: "a name in that path is longer than the file system allows (255 bytes): choose a "
                                f"shorter {option}" + (" or job name" if "--root" in option else ""),
            errno.EISDIR: f"a folder stands where a file goes: move it or choose another {option}",
            errno.ELOOP: f"the path loops through symbolic links: choose another {option}",
            }.get(code, "a folder on that path does not exist and cannot be made there (a pseudo file system "
                        f"such as /proc?): choose another {option}")


def short_path(path: object, limit: int = 160) -> str:
    """A path for a one-line message: a very long one shortened in the middle."""
    text = str(path)
    return text if len(text) <= limit else f"{text[:70]}...{text[-70:]}"


def path_error_message(exc: OSError, option: str = "--root or --out") -> str:
    return f"{short_path(exc.filename or '')}: {exc.strerror or exc}; {path_hint(exc.errno, option)}"
