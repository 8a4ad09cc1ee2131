"""Faults of the disk, made for real on small tmpfs mounts: a disk that fills up during the stream, a
read-only output root, a run folder that turns read-only between stages. For each: the exit code, a
one-line message naming the path, the recorded state, no temporary leftovers, and a resume (once the
disk is fixed) whose outputs equal an uninterrupted run's. Needs root for `mount`; skipped otherwise."""

from __future__ import annotations

import json
import subprocess
import uuid
from pathlib import Path

import pytest

from tests.pipeline_support import (BUILDING, assert_same_outputs, cli_subprocess, job_dict, uninterrupted_run,
                                    write_job)

JOB = job_dict("disk", BUILDING, decode={"max_frames": 6})


def _mount(where: Path, size: str, read_only: bool = False) -> None:
    where.mkdir(parents=True, exist_ok=True)
    options = f"size={size}" + (",ro" if read_only else "")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True)
    if done.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or 'mount failed'}): needs root")


def _remount(where: Path, options: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{options}", str(where)], check=True)


@pytest.fixture
def mount_point(tmp_path):
    where = tmp_path / f"mnt-{uuid.uuid4().hex[:6]}"
    yield where
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return uninterrupted_run(tmp_path_factory.mktemp("reference"), JOB)


def _one_line_error(result, *needles: str) -> str:
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith("Error: "), result.stderr
    for needle in needles:
        assert needle in line, line
    return line


def _leftovers(run_dir: Path) -> list[Path]:
    return [p for p in run_dir.rglob(".*") if ".tmp-" in p.name]


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_stream_refused_before_it_starts_when_its_outputs_cannot_fit(tmp_path, mount_point, reference):
    # Room for the decoded frames (~0.2 MB) but not for the stream's arrays (~0.3 MB a frame): the stage is
    # refused before its first frame, with what it needs and what is free.
    _mount(mount_point, "900k")
    job = write_job(tmp_path / "disk.toml", JOB)
    result = cli_subprocess("run", str(job), "--root", str(mount_point))
    assert result.returncode == 1, result.stderr
    line = _one_line_error(result, "failed in stream", "the stream stage needs about", "GiB free")
    run_dir = mount_point / "disk"
    state = json.loads((run_dir / "state.json").read_text())
    assert state["state"] == "failed" and state["stage"] == "stream" and "needs about" in state["error"], line
    assert not (run_dir / "stream").exists() and (run_dir / "frames" / "frames.parquet").is_file()
    _remount(mount_point, "size=64m")
    resumed = cli_subprocess("resume", str(run_dir))
    assert resumed.returncode == 0, resumed.stderr
    assert_same_outputs(reference, run_dir)


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_disk_full_during_stream_then_resume(tmp_path, mount_point, reference):
    # The check before the stage turned off: the disk fills up while the stream writes.
    _mount(mount_point, "900k")
    job = write_job(tmp_path / "disk.toml", {**JOB, "limits": {"check_disk": False}})
    result = cli_subprocess("run", str(job), "--root", str(mount_point))
    assert result.returncode == 1, result.stderr
    _one_line_error(result, "No space left on device", "failed in stream", "MiB free there")
    run_dir = mount_point / "disk"
    state = json.loads((run_dir / "state.json").read_text())
    assert state["state"] == "failed" and state["stage"] == "stream" and "No space left" in state["error"]
    assert not _leftovers(run_dir)
    _remount(mount_point, "size=64m")
    resumed = cli_subprocess("resume", str(run_dir))
    assert resumed.returncode == 0, resumed.stderr
    assert_same_outputs(reference, run_dir)


def test_read_only_root_is_one_line(tmp_path, mount_point):
    _mount(mount_point, "1m", read_only=True)
    job = write_job(tmp_path / "disk.toml", JOB)
    result = cli_subprocess("run", str(job), "--root", str(mount_point))
    assert result.returncode == 1
    line = _one_line_error(result, "Read-only file system", str(mount_point))
    assert "free there" not in line, line        # read-only is the cause, not space


@pytest.mark.slow        # real faults in real processes, 20-45 s each: CI's slow run
def test_run_folder_turns_read_only_between_stages(tmp_path, mount_point, reference):
    _mount(mount_point, "64m")
    job = write_job(tmp_path / "disk.toml", JOB)
    assert cli_subprocess("run", str(job), "--root", str(mount_point), "--until", "decode").returncode == 0
    _remount(mount_point, "ro")
    result = cli_subprocess("run", str(job), "--root", str(mount_point))
    assert result.returncode == 1
    _one_line_error(result, "Read-only file system")
    _remount(mount_point, "rw")
    resumed = cli_subprocess("run", str(job), "--root", str(mount_point))
    assert resumed.returncode == 0, resumed.stderr
    assert_same_outputs(reference, mount_point / "disk")


def test_free_space_is_named_only_when_space_is_the_cause(tmp_path, mount_point):
    """The message of a real write error: a full disk says how much is free there, a read-only one does not
    (its free space is no cause and no remedy)."""
    from ghost_pipe.jobs.runner import disk_error_message

    _mount(mount_point, "64k")
    with pytest.raises(OSError) as full:
        (mount_point / "big.bin").write_bytes(b"\0" * 2**20)
    line = disk_error_message(full.value, mount_point)
    assert line.startswith(f"{mount_point}: No space left on device (") and "MiB free there); " in line, line
    _remount(mount_point, "ro")
    with pytest.raises(OSError) as read_only:
        (mount_point / "small.txt").write_text("x")
    line = disk_error_message(read_only.value, mount_point)
    assert line == (f"{mount_point / 'small.txt'}: Read-only file system; the file system is read-only: "
                    "choose a writable --root"), line


@pytest.mark.slow        # real faults in real processes: CI's slow run
def test_disk_full_during_an_export_keeps_the_previous_one(tmp_path, mount_point, reference):
    """An export to a tmpfs too small for it: one line naming the export and what to do, the earlier export
    left whole (no truncated file under a final name), no temporary folder; with room, the export is written."""
    import shutil
    _mount(mount_point, "256k")
    out = mount_point / "ply"
    first = cli_subprocess("export", str(reference), "--format", "tum", "--out", str(out))
    assert first.returncode == 0, first.stderr
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    result = cli_subprocess("export", str(reference), "--format", "ply", "--out", str(out))
    assert result.returncode == 1
    line = _one_line_error(result, str(out), "the ply export failed", "the previous export is kept")
    assert "No space left" in line, line
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in mount_point.iterdir() if ".tmp-" in p.name]
    _remount(mount_point, "size=64m")
    again = cli_subprocess("export", str(reference), "--format", "ply", "--out", str(out))
    assert again.returncode == 0, again.stderr
    assert (out / "fused.ply").read_bytes() == (reference / "fused.ply").read_bytes()
    shutil.rmtree(out)


def test_an_export_will_not_replace_a_folder_it_did_not_write(tmp_path, reference):
    mine = tmp_path / "photos"
    mine.mkdir()
    (mine / "keep.jpg").write_bytes(b"x")
    result = cli_subprocess("export", str(reference), "--format", "tum", "--out", str(mine))
    assert result.returncode == 1
    _one_line_error(result, str(mine), "not an earlier ghost-pipe export")
    assert sorted(p.name for p in mine.iterdir()) == ["keep.jpg"]


@pytest.mark.slow        # real faults in real processes: CI's slow run
@pytest.mark.parametrize("stage", ["track", "refine", "fuse", "mesh"])
def test_disk_full_in_a_later_stage_is_one_line_with_the_state_recorded(tmp_path, mount_point, stage):
    """The disk fills between the stream and `stage` (refine forced on the short run): one line, the state
    `failed` naming the stage, no temporary folder left; with room, the run finishes."""
    import os
    data = job_dict("disk", BUILDING, decode={"max_frames": 6}, refine={"min_frames": 2})
    job = write_job(tmp_path / "disk.toml", data)
    _mount(mount_point, "64m")
    before = {"track": "stream", "refine": "track", "fuse": "refine", "mesh": "fuse"}[stage]
    assert cli_subprocess("run", str(job), "--root", str(mount_point), "--until", before).returncode == 0
    st = os.statvfs(mount_point)
    used = (st.f_blocks - st.f_bfree) * st.f_frsize
    _remount(mount_point, f"size={used + 16384}")
    result = cli_subprocess("run", str(job), "--root", str(mount_point))
    assert result.returncode == 1
    _one_line_error(result, "No space left on device")
    run_dir = mount_point / "disk"
    state = json.loads((run_dir / "state.json").read_text())
    assert state["state"] == "failed" and state.get("stage") == stage, state
    assert not _leftovers(run_dir)
    _remount(mount_point, "size=64m")
    assert cli_subprocess("run", str(job), "--root", str(mount_point)).returncode == 0
