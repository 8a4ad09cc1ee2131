"""Decode stage: a video, an image folder or a benchmark sequence -> frames at model resolution, lossless.

    frames/images/000000.png ...   the model's input after the official preprocessing, as 8-bit PNG: the
                                   preprocessing quantises to uint8 before dividing by 255, so the PNG holds
                                   exactly the tensor the model sees
    frames/frames.parquet          frame index, source frame index, container timestamp, sizes, each frame's
                                   source -> model pixel map; with known intrinsics ([input] intrinsics or
                                   intrinsics_file) the camera at the source resolution in its file metadata
                                   (a per-frame table's: each decoded frame's, in frame_index order)

Frames are read one at a time from the dataset readers (`ghost_pipe.datasets`); the whole video is never in
memory. The folder is built under a temporary name and renamed when complete.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import asdict
from pathlib import Path

import cv2

from ghost_pipe.datasets.calibration import CalibrationError, KnownIntrinsics, PerFrameIntrinsics
from ghost_pipe.datasets.frame import DatasetError
from ghost_pipe.io.atomic import commit_dir
from ghost_pipe.io.parquet_schemas import (FRAMES_SCHEMA, KNOWN_INTRINSICS_META, SOURCE_MAP_COLUMNS, make_table,
                                           write_table_atomic)
from ghost_pipe.io.run_folder import FRAMES_DIR, FRAMES_TABLE
from ghost_pipe.model.heap_reuse import keep_freed_memory
from ghost_pipe.stages.context import StageContext, StageError
from ghost_pipe.stages.inputs import (DecodeParams, iter_selected, open_source, preprocess, quantise, selected_indices,
                                      source_to_model, upright_turn)


def run_decode(ctx: StageContext, input_path: str | Path, kind: str, p: DecodeParams,
               known: KnownIntrinsics | PerFrameIntrinsics | None = None) -> dict:
    """Write frames/ (PNG per frame + frames.parquet). Returns a summary for the stage manifest.

    `known`: the input's known camera at the source resolution; every frame must fit it (its size, the
    principal point inside), and frames.parquet records it (file metadata KNOWN_INTRINSICS_META) beside
    each frame's source -> model pixel map, which takes it to the model's grid (stages/intrinsics.py). A
    per-frame table (PerFrameIntrinsics) needs a row for every decoded source frame; each frame's camera is
    recorded, in frame_index order."""
    p.validate()
    # Each decoded frame is a fresh 6 MB array at 1080p, which glibc would map and unmap anew every frame (a
    # thousand page faults a frame with PyAV's arrays: tests/benchmarks/README.md, "Video decode"); kept
    # freed memory reuses it, as the CPU step does.
    keep_freed_memory()
    source, kind = open_source(input_path, kind)
    # The reader's warnings (a benchmark scene of another length) and the calibration's (distortion ignored).
    for message in (*getattr(source, "warnings", ()), *(known.warnings if known else ())):
        ctx.warn(message)
        ctx.emit("input_warning", message=message)
    final = ctx.path(FRAMES_DIR)
    tmp = ctx.path(f".{FRAMES_DIR}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "images").mkdir(parents=True)
    columns: dict[str, list] = {name: [] for name in FRAMES_SCHEMA.names}
    size: tuple[int, int] | None = None
    fits: tuple[int, int] | None = None                  # the source size checked against `known`
    per_frame = isinstance(known, PerFrameIntrinsics)
    cameras: dict[str, list[float]] = {k: [] for k in ("fx", "fy", "cx", "cy")}   # a per-frame table's, decoded
    total = len(selected_indices(source, p)) if len(source) else None
    bar = ctx.progress(total=total, desc="decode")
    try:
        for frame in iter_selected(source, p):
            ctx.check_stop()
            if known is not None and (per_frame or (frame.width, frame.height) != fits):
                if fits is not None and (frame.width, frame.height) != fits:  # a camera in pixels: of one size
                    raise StageError(f"{frame.path or input_path}: frame {frame.source_index} is "
                                     f"{frame.width}x{frame.height}, the first {fits[0]}x{fits[1]}: known intrinsics "
                                     f"({known.origin}) are for one source size; give frames of one size")
                try:
                    camera = known.camera_for(frame.source_index)
                    camera.check_frame(frame.width, frame.height, f"frame {frame.source_index} of {input_path}",
                                       upright_turn(source))
                except CalibrationError as exc:
                    raise StageError(str(exc)) from None
                fits = (frame.width, frame.height)
                if per_frame:
                    for key in cameras:
                        cameras[key].append(getattr(camera, key))
            image = preprocess(frame, p)
            if size is None:
                size = (image.shape[1], image.shape[2])
            elif (image.shape[1], image.shape[2]) != size:
                raise StageError(f"{frame.path}: frame {frame.source_index} is {image.shape[2]}x{image.shape[1]} "
                                 f"after preprocessing, the first frame {size[1]}x{size[0]}: mixed frame sizes "
                                 "are not supported")
            name = f"images/{frame.index:06d}.png"
            # PNG level 1: lossless and fast; the frames are read back once per later stage.
            if not cv2.imwrite(str(tmp / name), cv2.cvtColor(quantise(image), cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_PNG_COMPRESSION, 1]):
                raise StageError(f"{tmp / name}: cannot write frame (disk full?)")
            columns["frame_index"].append(frame.index)
            columns["source_frame_index"].append(frame.source_index)
            columns["timestamp_s"].append(frame.timestamp)
            columns["image_path"].append(f"{FRAMES_DIR}/{name}")
            columns["width_px"].append(size[1])
            columns["height_px"].append(size[0])
            columns["orig_width_px"].append(frame.width)
            columns["orig_height_px"].append(frame.height)
            for key, value in zip(SOURCE_MAP_COLUMNS, source_to_model(frame, p, *size)):
                columns[key].append(value)
            bar.update(1)
            ctx.on_progress("decode", len(columns["frame_index"]), total or 0)
    except DatasetError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise StageError(str(exc)) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        bar.close()
    n = len(columns["frame_index"])
    if n == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        raise StageError(f"{input_path}: no frames decoded (selection {asdict(p)})")
    missing = (total or 0) - n
    if missing > 0:
        # The source declared more than it gave (a video whose index survived a cut, a container's count).
        last = columns["source_frame_index"][-1]
        message = (f"{input_path}: declares {len(source)} frames ({total} selected) but only {n} decoded; the "
                   f"input ends after source frame {last} (a truncated or damaged file?)")
        if p.require_all_frames:
            shutil.rmtree(tmp, ignore_errors=True)
            raise StageError(message + "; [decode] require_all_frames = true refuses it")
        ctx.warn(message + "; the run goes on with what decoded ([decode] require_all_frames = true refuses)")
        ctx.emit("input_truncated", declared=len(source), selected=total, decoded=n, last_source_frame=last)
    meta = {"source_path": str(Path(input_path).resolve()), "source_kind": kind,
            "source_frames": len(source), "fps": getattr(source, "fps", None),
            "preprocess_mode": p.mode, "target_width": p.width,
            "scale_units": "none (no world quantities in this table)"}
    summary_known = None
    if per_frame:
        meta[KNOWN_INTRINSICS_META] = {"per_frame": cameras, "width": fits[0], "height": fits[1],
                                       "origin": known.origin}
        summary_known = {"per_frame": n, "fx_range": [min(cameras["fx"]), max(cameras["fx"])],
                         "width": fits[0], "height": fits[1], "origin": known.origin}
    elif known is not None:                # absent without known intrinsics: the table's bytes stay as they were
        meta[KNOWN_INTRINSICS_META] = summary_known = {
            "fx": known.fx, "fy": known.fy, "cx": known.cx, "cy": known.cy,
            "width": fits[0], "height": fits[1], "origin": known.origin}
    write_table_atomic(make_table(columns, FRAMES_SCHEMA, meta), tmp / Path(FRAMES_TABLE).name)
    commit_dir(tmp, final)
    return {"frames": n, "height": size[0], "width": size[1], "kind": kind, "source_frames": len(source),
            **({"frames_selected": total, "frames_missing": missing} if missing > 0 else {}),
            **({"known_intrinsics": summary_known} if known is not None else {})}
