"""An output path that cannot be made (under a regular file, a name longer than the file system allows, a
folder under /proc) is a one-line error naming the path and what to do, exit 1, no traceback: for a run's
--root and for an export's --out."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.pipeline_support import BUILDING, cli, oracle_run


def _bad_places(tmp_path: Path) -> dict[str, tuple[Path, tuple[str, str]]]:
    """Each place: the path, and the cause and the hint its error must name."""
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder\n")
    return {"under a file": (a_file / "sub", ("Not a directory", "a part of that path is a file, not a folder")),
            "too long": (tmp_path / ("x" * 300), ("File name too long", "a name in that path is longer than the "
                                                                       "file system allows (255 bytes)")),
            "under /proc": (Path("/proc/ghost-pipe-test"), ("No such file or directory", "a folder on that path "
                                                            "does not exist and cannot be made there"))}


@pytest.mark.parametrize("place", ["under a file", "too long", "under /proc"])
def test_a_root_that_cannot_be_made_is_one_line(tmp_path, place):
    root, expected = _bad_places(tmp_path)[place]
    result = cli("submit", str(BUILDING), "--root", str(root))
    assert result.exit_code == 1, result.output
    last = result.output.strip().splitlines()[-1]
    assert last.startswith("Error: ") and all(e in last for e in expected), result.output
    assert "Traceback" not in result.output
    assert "choose" in last                                   # what to do


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    root = tmp_path_factory.mktemp("paths")
    run_dir, _ = oracle_run(root, frames=6)
    return run_dir


@pytest.mark.parametrize("place", ["under a file", "too long", "under /proc"])
def test_an_export_out_that_cannot_be_made_is_one_line_and_writes_nothing(finished, tmp_path, place):
    out, expected = _bad_places(tmp_path)[place]
    result = cli("export", finished.name, "--root", str(finished.parent), "--format", "ply", "--out", str(out))
    assert result.exit_code == 1, result.output
    last = result.output.strip().splitlines()[-1]
    assert last.startswith("Error: ") and all(e in last for e in expected), result.output
    assert "Traceback" not in result.output
    assert "nothing was written" in last and "--out" in last
    assert not (finished / "export").exists()
