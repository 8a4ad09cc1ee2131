"""Formats of the run folder: snapshots (safetensors + JSON + manifest), PLY, Parquet schemas, TOML writing."""

from __future__ import annotations

import json
import os
import tomllib

import numpy as np
import open3d as o3d
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from ghost_pipe.io.parquet_schemas import (FRAMES_SCHEMA, SCALE_UNITS, WORLD_FRAME, make_table, read_metadata,
                                           write_table_atomic)
from ghost_pipe.io.ply import read_ply_header, write_mesh, write_point_cloud
from ghost_pipe.io.snapshot import (SnapshotError, latest_valid_snapshot, list_snapshots, prune_snapshots,
                                    read_snapshot, write_snapshot)
from ghost_pipe.io.toml_writer import dumps

from conftest import random_frames


def _state() -> dict:
    g = torch.Generator().manual_seed(3)
    return {
        "frames_seen": 7, "cache.num_layers": 2, "name": "ghost", "weights": [0.5, 0.25], "none": None,
        "nested": {"a": 1}, "flag": True,
        "cache.0.k": torch.randn(1, 4, 6, 8, generator=g),
        "cache.0.v": torch.randn(1, 4, 6, 8, generator=g).to(torch.bfloat16),
        "cache.0.frame_index": torch.arange(6),
        "cache.1.k": torch.empty(1, 4, 0, 8),
        "scalar": torch.tensor(2.5, dtype=torch.float64),
    }


def _same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key, value in a.items():
        if isinstance(value, torch.Tensor):
            assert b[key].dtype == value.dtype and b[key].shape == value.shape
            assert torch.equal(b[key], value), key
        else:
            assert b[key] == value and type(b[key]) is type(value), key


def test_snapshot_round_trip_without_pickle(tmp_path):
    state = _state()
    path = write_snapshot(tmp_path, 0, state, {"chunk_index": 0, "stage_key": "k"})
    assert sorted(p.name for p in path.iterdir()) == ["MANIFEST.json", "tensors.safetensors", "values.json"]
    loaded, meta = read_snapshot(path)
    _same(state, loaded)
    assert meta == {"chunk_index": 0, "stage_key": "k"}
    # safetensors: an 8-byte little-endian header length, then a JSON header; no pickle opcode stream.
    raw = (path / "tensors.safetensors").read_bytes()
    header = json.loads(raw[8: 8 + int.from_bytes(raw[:8], "little")])
    assert header["cache.0.v"]["dtype"] == "BF16" and not raw.startswith(b"\x80")
    manifest = json.loads((path / "MANIFEST.json").read_text())
    assert manifest["files"]["tensors.safetensors"]["size"] == len(raw)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())   # no temporary left behind


def test_snapshot_rejects_values_json_cannot_hold(tmp_path):
    with pytest.raises(TypeError, match="tuple"):
        write_snapshot(tmp_path, 0, {"x": (1, 2)})
    with pytest.raises(TypeError, match="nan"):
        write_snapshot(tmp_path, 1, {"x": float("nan")})


@pytest.mark.parametrize("damage", ["truncate", "flip", "no_manifest", "bad_json"])
def test_damaged_snapshot_falls_back_to_previous(tmp_path, damage):
    write_snapshot(tmp_path, 0, {"frames_seen": 1, "t": torch.ones(3)})
    newest = write_snapshot(tmp_path, 1, {"frames_seen": 2, "t": torch.full((3,), 2.0)})
    tensors = newest / "tensors.safetensors"
    if damage == "truncate":
        os.truncate(tensors, tensors.stat().st_size - 5)
    elif damage == "flip":
        data = bytearray(tensors.read_bytes())
        data[-1] ^= 0xFF
        tensors.write_bytes(bytes(data))
    elif damage == "no_manifest":
        (newest / "MANIFEST.json").unlink()
    else:
        (newest / "values.json").write_text("{")
    with pytest.raises(SnapshotError):
        read_snapshot(newest)
    warnings = []
    index, state, _ = latest_valid_snapshot(tmp_path, warn=lambda p, r: warnings.append((p.name, r)))
    assert index == 0 and state["frames_seen"] == 1 and torch.equal(state["t"], torch.ones(3))
    assert [w[0] for w in warnings] == ["snap-00001"]


def test_snapshot_accept_and_prune(tmp_path):
    for i in range(4):
        write_snapshot(tmp_path, i, {"i": i}, {"stage_key": "old" if i == 3 else "new"})
    (tmp_path / ".snap-00004.tmp-99").mkdir()          # a write that was killed
    found = latest_valid_snapshot(tmp_path, accept=lambda m: None if m["stage_key"] == "new" else "other key")
    assert found[0] == 2
    prune_snapshots(tmp_path, keep=2)
    assert [i for i, _ in list_snapshots(tmp_path)] == [2, 3]
    assert not (tmp_path / ".snap-00004.tmp-99").exists()
    prune_snapshots(tmp_path, keep=2, above=2)
    assert [i for i, _ in list_snapshots(tmp_path)] == [2]


@pytest.fixture
def one_thread():
    # Two torch threads on a shared 2-core machine can be 50x slower than one (spinning OpenMP workers).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_model_state_snapshot_continues_bit_identically(tmp_path, tiny_model, one_thread):
    frames = random_frames(5)
    state = tiny_model.new_state()
    for t in range(3):
        tiny_model.step(frames[t], state)
    write_snapshot(tmp_path, 0, state.state_dict())
    restored = tiny_model.new_state()
    restored.load_state_dict(read_snapshot(tmp_path / "snap-00000")[0])
    for t in range(3, 5):
        a, b = tiny_model.step(frames[t], state), tiny_model.step(frames[t], restored)
        assert torch.equal(a.depth, b.depth) and torch.equal(a.points, b.points) and torch.equal(a.pose_enc, b.pose_enc)


def test_point_cloud_ply_opens_in_open3d(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(1000, 3))
    rgb = rng.integers(0, 256, size=(1000, 3), dtype=np.uint8)
    conf = rng.uniform(1, 5, size=1000)
    path = tmp_path / "cloud.ply"
    write_point_cloud(path, xyz, rgb, conf, comments=["scale_units normalized"])
    header = read_ply_header(path)
    assert header[1] == "format binary_little_endian 1.0"
    assert header[header.index("element vertex 1000") + 1:-1] == [
        "property float x", "property float y", "property float z", "property uchar red",
        "property uchar green", "property uchar blue", "property float scalar_confidence"]
    assert path.stat().st_size == len("\n".join(header)) + 1 + 1000 * 19
    cloud = o3d.t.io.read_point_cloud(str(path))
    assert len(cloud.point.positions) == 1000
    np.testing.assert_array_equal(cloud.point.positions.numpy(), xyz.astype(np.float32))
    assert cloud.point.colors.numpy().dtype == np.uint8
    np.testing.assert_array_equal(cloud.point.colors.numpy(), rgb)
    np.testing.assert_array_equal(cloud.point.scalar_confidence.numpy().reshape(-1), conf.astype(np.float32))
    assert len(o3d.io.read_point_cloud(str(path)).points) == 1000          # the legacy reader too


def test_mesh_ply_opens_in_open3d(tmp_path):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [9, 9, 9]], np.uint8)
    path = tmp_path / "mesh.ply"
    write_mesh(path, vertices, rgb, faces, normals=vertices)
    assert "property list uchar int vertex_indices" in read_ply_header(path)
    mesh = o3d.io.read_triangle_mesh(str(path))
    np.testing.assert_array_equal(np.asarray(mesh.triangles), faces)
    np.testing.assert_allclose(np.asarray(mesh.vertices), vertices)
    np.testing.assert_allclose(np.asarray(mesh.vertex_colors), rgb / 255.0)
    with pytest.raises(ValueError, match="out of range"):
        write_mesh(path, vertices, rgb, faces + 1)


def test_parquet_schema_and_metadata(tmp_path):
    columns = {"frame_index": [0, 1], "source_frame_index": [0, 5], "timestamp_s": [0.0, None],
               "image_path": ["frames/images/000000.png", "frames/images/000001.png"], "width_px": [126, 126],
               "height_px": [98, 98], "orig_width_px": [512, 512], "orig_height_px": [384, 384],
               "src_scale_x": [0.25, 0.25], "src_scale_y": [0.25, 0.25], "src_offset_x": [-0.375, -0.375],
               "src_offset_y": [-0.375, -0.375]}
    path = tmp_path / "frames.parquet"
    write_table_atomic(make_table(columns, FRAMES_SCHEMA, {"source_kind": "images", "fps": None}), path)
    table = pq.read_table(path)
    assert table.schema.equals(FRAMES_SCHEMA, check_metadata=False)
    assert table.column("timestamp_s").to_pylist() == [0.0, None]
    meta = read_metadata(path)
    assert meta["world_frame"] == WORLD_FRAME and meta["scale_units"] == SCALE_UNITS == "normalized"
    assert meta["source_kind"] == "images" and meta["fps"] == "null"
    with pytest.raises(ValueError, match="missing"):
        make_table({"frame_index": [0]}, FRAMES_SCHEMA)
    with pytest.raises((pa.ArrowInvalid, pa.ArrowTypeError, TypeError)):
        make_table({**columns, "width_px": ["wide", "wide"]}, FRAMES_SCHEMA)


def test_toml_writer_round_trips():
    data = {"job": {"name": "a b", "quote": 'say "hi"\n\ttab \\ back', "unicode": "Zürich"},
            "input": {"path": "/x/y", "n": 3, "f": 0.1, "big": 1e-7, "whole": 2.0, "neg": -1, "on": True},
            "stream": {"list": [1, 2, 3], "strs": ["a", "b"], "policy_params": {}},
            "fuse": {"inf": float("inf")}, "weird key": {"k.x": 1}}
    assert tomllib.loads(dumps(data)) == data
