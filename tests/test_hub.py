"""Checkpoints from the Hugging Face Hub (issue 16): `ghost-pipe fetch-checkpoint` and hf:// names in job
files, against a local cache laid out exactly as huggingface_hub lays it out, offline: never the network.

The layout (huggingface_hub's cache): models--OWNER--REPO/blobs/<sha256 of the content> holds the bytes,
refs/main the commit hash, snapshots/<commit>/<file> a relative symlink to the blob."""

from __future__ import annotations

import hashlib
import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("huggingface_hub")

from ghost_pipe.datasets.synthetic import write_scene  # noqa: E402
from ghost_pipe.model import load_streamvggt  # noqa: E402
from tests.pipeline_support import cli, cli_subprocess, job_dict, write_job  # noqa: E402

COMMIT = "0123456789abcdef0123456789abcdef01234567"


def hub_cache(cache: Path, repo_id: str, filename: str, content: bytes, blob_name: str | None = None) -> Path:
    """Lay out one file of `repo_id` as huggingface_hub's cache does; returns the snapshot path."""
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    digest = blob_name or hashlib.sha256(content).hexdigest()
    (repo / "blobs").mkdir(parents=True)
    (repo / "blobs" / digest).write_bytes(content)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(COMMIT)
    snapshot = repo / "snapshots" / COMMIT / filename
    snapshot.parent.mkdir(parents=True)
    os.symlink(os.path.relpath(repo / "blobs" / digest, snapshot.parent), snapshot)
    return snapshot


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory) -> bytes:
    """The tiny preset's weights (seed 5) as a flat .pth, as the official checkpoints.pth is laid out."""
    path = tmp_path_factory.mktemp("weights") / "checkpoints.pth"
    torch.save(load_streamvggt(None, preset="tiny", seed=5).state_dict(), path)
    return path.read_bytes()


def test_fetch_checkpoint_finds_checks_and_loads_the_cached_file(tmp_path, tiny_checkpoint):
    cache = tmp_path / "hub"
    snapshot = hub_cache(cache, "lch01/StreamVGGT", "checkpoints.pth", tiny_checkpoint)
    result = cli("fetch-checkpoint", "streamvggt", "--cache-dir", str(cache), "--offline", "--preset", "tiny")
    assert result.exit_code == 0, result.output
    sha = hashlib.sha256(tiny_checkpoint).hexdigest()
    assert str(snapshot) in result.output and sha in result.output
    assert f"{len(tiny_checkpoint):,} bytes" in result.output
    assert "cached blob's name" in result.output and "loaded strictly as preset tiny" in result.output
    assert 'checkpoint = "hf://lch01/StreamVGGT/checkpoints.pth"' in result.output


def test_fetch_checkpoint_refuses_a_corrupt_blob_and_a_wrong_architecture(tmp_path, tiny_checkpoint):
    cache = tmp_path / "hub"
    hub_cache(cache, "lch01/StreamVGGT", "checkpoints.pth", tiny_checkpoint[:-100], blob_name="ab" * 32)
    result = cli("fetch-checkpoint", "streamvggt", "--cache-dir", str(cache), "--offline", "--preset", "tiny")
    assert result.exit_code == 1 and "corrupt" in result.output and "ab" * 32 in result.output
    assert "Traceback" not in result.output

    other = tmp_path / "hub2"
    hub_cache(other, "facebook/VGGT-1B", "model.pt", tiny_checkpoint)
    result = cli("fetch-checkpoint", "vggt-1b", "--cache-dir", str(other), "--offline", "--preset", "small")
    assert result.exit_code == 1 and "does not load as preset small" in result.output


def test_without_network_or_cache_the_error_says_where_to_put_the_file(tmp_path):
    result = cli("fetch-checkpoint", "hf://lch01/StreamVGGT/checkpoints.pth", "--cache-dir", str(tmp_path),
                 "--offline", "--no-load")
    assert result.exit_code == 1
    assert "https://huggingface.co/lch01/StreamVGGT/resolve/main/checkpoints.pth" in result.output
    assert "the Hub was not asked (offline)" in result.output       # --offline: never "not reached"
    # Where the size and SHA-256 are shown, the command that checks a hand download, and where it goes.
    assert "https://huggingface.co/lch01/StreamVGGT/blob/main/checkpoints.pth" in result.output
    assert "--from DOWNLOADED_FILE --sha256" in result.output and "[model] checkpoint" in result.output
    assert "checkpoints/lch01--StreamVGGT/checkpoints.pth" in result.output
    assert len(result.output.strip().splitlines()) == 2 and "Traceback" not in result.output
    result = cli("fetch-checkpoint", "hf://lch01", "--offline")
    assert result.exit_code == 2 and "OWNER/REPO/FILE" in result.output


def test_a_hand_download_is_checked_and_put_in_place(tmp_path, tiny_checkpoint, monkeypatch):
    """--from FILE --sha256 HEX: the file's digest against the given one, a strict load, a copy at the
    destination the offline error named, and the job-file line pointing at it. A wrong digest is refused
    and nothing appears at the destination."""
    monkeypatch.setenv("GHOST_PIPE_CACHE", str(tmp_path / "cache"))
    download = tmp_path / "Downloads" / "checkpoints.pth"
    download.parent.mkdir()
    download.write_bytes(tiny_checkpoint)
    dest = tmp_path / "cache" / "checkpoints" / "lch01--StreamVGGT" / "checkpoints.pth"
    wrong = "0" * 64
    result = cli("fetch-checkpoint", "--from", str(download), "--sha256", wrong, "--preset", "tiny")
    assert result.exit_code == 1 and f"differs from --sha256 {wrong}" in result.output
    assert not dest.parent.exists() or not any(dest.parent.iterdir())

    sha = hashlib.sha256(tiny_checkpoint).hexdigest()
    result = cli("fetch-checkpoint", "--from", str(download), "--sha256", sha.upper(), "--preset", "tiny")
    assert result.exit_code == 0, result.output
    assert dest.read_bytes() == tiny_checkpoint and not list(dest.parent.glob(".*tmp*"))
    assert f"{len(tiny_checkpoint):,} bytes, SHA-256 {sha} (checked against --sha256" in result.output
    assert "loaded strictly as preset tiny" in result.output
    assert f'checkpoint = "{dest}"' in result.output

    out = tmp_path / "ckpt"
    result = cli("fetch-checkpoint", "--from", str(download), "--out", str(out), "--no-load")
    assert result.exit_code == 0 and (out / "checkpoints.pth").read_bytes() == tiny_checkpoint
    assert "compare it with the Hub page's" in result.output
    result = cli("fetch-checkpoint", "--sha256", sha)
    assert result.exit_code == 2 and "--from" in result.output


@pytest.mark.slow     # three CLI processes (23 s); the cache lookups (fetch-checkpoint) run in the default suite
def test_a_job_names_the_checkpoint_by_hub_path(tmp_path, tiny_checkpoint):
    """The same weights by hf:// name and by local path: the same stream, and the manifest's SHA-256 is the
    blob's. Not in the cache: the job fails before any work, saying how to fetch it."""
    write_scene(tmp_path / "scene", 4, seed=2, width=168, height=126)
    cache = tmp_path / "hub"
    snapshot = hub_cache(cache, "lch01/StreamVGGT", "checkpoints.pth", tiny_checkpoint)
    env = {"HF_HUB_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    runs = {}
    for name, checkpoint in (("byname", "hf://lch01/StreamVGGT/checkpoints.pth"), ("bypath", str(snapshot))):
        job = write_job(tmp_path / f"{name}.toml", job_dict(name, tmp_path / "scene" / "seq-01", "7scenes",
                                                             model={"checkpoint": checkpoint}))
        done = cli_subprocess("run", str(job), "--root", str(tmp_path / "out"), "--until", "stream", env=env)
        assert done.returncode == 0, done.stderr
        runs[name] = tmp_path / "out" / name
    a = np.load(runs["byname"] / "stream" / "chunk-00000" / "depth.npy")
    b = np.load(runs["bypath"] / "stream" / "chunk-00000" / "depth.npy")
    assert np.array_equal(a, b)
    manifest = json.loads((runs["byname"] / "manifests" / "stream.json").read_text())
    assert hashlib.sha256(tiny_checkpoint).hexdigest() in json.dumps(manifest)

    missing = write_job(tmp_path / "missing.toml", job_dict("missing", tmp_path / "scene" / "seq-01", "7scenes",
                                                            model={"checkpoint": "hf://facebook/VGGT-1B/model.pt"}))
    done = cli_subprocess("plan", str(missing), "--root", str(tmp_path / "out"), env=env)
    assert done.returncode == 2 and "ghost-pipe fetch-checkpoint hf://facebook/VGGT-1B/model.pt" in done.stderr
    assert "Traceback" not in done.stderr


def test_an_unreachable_hub_falls_back_to_the_cache(tmp_path, tiny_checkpoint):
    """Without --offline the Hub is asked first; here its endpoint is a closed local port (no network is
    touched): the refusal is a one-line note and the cached file is found and checked."""
    cache = tmp_path / "hub"
    hub_cache(cache, "lch01/StreamVGGT", "checkpoints.pth", tiny_checkpoint)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]          # closed once the block ends: connections are refused
    done = cli_subprocess("fetch-checkpoint", "--preset", "tiny", env={
        "HF_HUB_CACHE": str(cache), "HF_ENDPOINT": f"http://127.0.0.1:{port}", "HF_HUB_ETAG_TIMEOUT": "2"})
    assert done.returncode == 0, done.stderr
    assert "out of reach" in done.stdout and "loaded strictly as preset tiny" in done.stdout


def test_a_missing_local_checkpoint_says_how_to_get_one(tmp_path):
    """Not only "file not found": the error points at fetch-checkpoint (and at hf:// names)."""
    from tests.pipeline_support import BUILDING, cli
    result = cli("submit", str(BUILDING), "--root", str(tmp_path / "out"), "--checkpoint", str(tmp_path / "x.pt"))
    assert result.exit_code == 2, result.output
    last = result.output.strip().splitlines()[-1]
    assert f"checkpoint {tmp_path / 'x.pt'}: file not found; `ghost-pipe fetch-checkpoint` downloads" in last
    assert "hf://OWNER/REPO/FILE" in last and not (tmp_path / "out").exists()
