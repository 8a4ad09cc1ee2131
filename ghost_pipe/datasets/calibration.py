"""Known camera intrinsics of an input: `[input] intrinsics = [fx, fy, cx, cy]` or a calibration file.

    read_intrinsics_file(path)     a COLMAP cameras.txt (one camera: PINHOLE, SIMPLE_PINHOLE, or OPENCV with its
                                   distortion ignored, with a warning), a 3 x 3 text matrix, or a JSON object
                                   with fx, fy, cx, cy (and optionally width, height); or a per-frame table (a
                                   zooming video): a CSV `frame,fx,fy,cx,cy` or a JSON list of such objects
    from_values(values, origin)    the four numbers of `[input] intrinsics`
    from_exif(paths)               `[input] intrinsics = "exif"`: the photos' EXIF focal length (35 mm equivalent)
    KnownIntrinsics.check_frame    the source frames' size against the calibration's (principal point inside)
    PerFrameIntrinsics             one camera per source frame index; `camera_for(i)` is frame i's (both kinds
                                   answer it: the single camera is every frame's)
    map_intrinsics(K, s, o)        a camera through a crop and resize: the model-grid K from the source K
    unmap_intrinsics(K, s, o)      its inverse: the source K from the model-grid K (the crop or pad undone)

Pixels at the source resolution, pixel centres at integer coordinates (OpenCV's convention, and the run
folder's: parquet_schemas.INTRINSICS_UNITS). COLMAP puts the centre of the top-left pixel at (0.5, 0.5), so
a cameras.txt principal point moves by half a pixel on the way in (as io/colmap.py adds it on the way out).
Every error is a `CalibrationError`: one line naming the file (or key), what is wrong and what to do.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# colmap/src/colmap/sensor/models.h: the parameters of the models read here, in order.
COLMAP_MODELS = {"SIMPLE_PINHOLE": ("f", "cx", "cy"), "PINHOLE": ("fx", "fy", "cx", "cy"),
                 "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")}
FILE_KINDS = ("a COLMAP cameras.txt, a 3x3 text matrix, a JSON with fx, fy, cx, cy, or a per-frame table (a CSV "
              "frame,fx,fy,cx,cy or a JSON list of objects with those keys)")
PER_FRAME_KEYS = ("frame", "fx", "fy", "cx", "cy")      # a per-frame table's columns: frame = source frame index


class CalibrationError(ValueError):
    """Known intrinsics that cannot be used: the message names the file or key, the problem and the fix."""


@dataclass(frozen=True)
class KnownIntrinsics:
    """A pinhole camera at the source resolution, pixel centres at integers."""

    fx: float
    fy: float
    cx: float
    cy: float
    origin: str                        # where it came from, for messages: "[input] intrinsics", a file's path
    width: int | None = None           # the image size the calibration declares (COLMAP, JSON), if any
    height: int | None = None
    warnings: tuple[str, ...] = ()     # what was ignored (an OPENCV camera's distortion)

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))    # 500 and 500.0: the same camera
            value = getattr(self, name)
            if not math.isfinite(value):
                raise CalibrationError(f"{self.origin}: {name} = {value!r} is not a finite number")
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise CalibrationError(f"{self.origin}: {name} = {getattr(self, name)!r} must be positive (a focal "
                                       "length in pixels at the source resolution)")
        for name in ("width", "height"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise CalibrationError(f"{self.origin}: {name} = {getattr(self, name)!r} must be positive")

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def record(self) -> dict:
        """What identifies the camera (the decode stage's key, frames.parquet's metadata): the values and the
        declared size, not where they were read from."""
        out = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.width is not None:
            out.update(width=self.width, height=self.height)
        return out

    def camera_for(self, source_index: int) -> KnownIntrinsics:
        """Source frame `source_index`'s camera: this one, for every frame."""
        return self

    def check_frame(self, width: int, height: int, where: str = "the input's frames",
                    turn_deg: int | None = None) -> None:
        """CalibrationError unless a `width` x `height` source frame fits: its size is the declared one (where
        one is declared) and the principal point lies inside it. `turn_deg`: the clockwise turn a video's
        display matrix gave its stored frames to make them upright (None: unknown, or a turn with a flip)."""
        if self.width is not None and (self.width, self.height) != (width, height):
            if (self.width, self.height) == (height, width):
                raise CalibrationError(f"{self.origin}: {self._turned_message(width, height, where, turn_deg)}")
            raise CalibrationError(
                f"{self.origin}: the calibration is for {self.width}x{self.height} images, {where} are "
                f"{width}x{height}: give intrinsics at the source resolution (scale fx and cx by "
                f"{width / self.width:.6g}, fy and cy by {height / self.height:.6g})")
        for name, value, extent, axis in (("cx", self.cx, width, "width"), ("cy", self.cy, height, "height")):
            if not -0.5 <= value <= extent - 0.5:
                raise CalibrationError(
                    f"{self.origin}: {name} = {value!r} is outside {where} ({width}x{height}: {axis} 0 to "
                    f"{extent - 0.5:g} px, pixel centres at integers); give the principal point in pixels at the "
                    "source resolution")

    def _turned_message(self, width: int, height: int, where: str, turn_deg: int | None) -> str:
        """A calibration of the frames as stored (a phone's sensor is landscape) for frames read upright (a
        portrait video's display matrix, a photo's EXIF orientation): scaling, the usual fix for a size, would
        be wrong; the camera turns with the picture."""
        said = (f"the calibration is for {self.width}x{self.height} images, {where} are {width}x{height}: the "
                "same size turned a quarter; frames are read upright, and the camera must be the upright frames'")
        if turn_deg == 90:        # stored (u, v) -> upright (H - 1 - v, u), H the stored height
            turned = (self.fy, self.fx, self.height - 1 - self.cy, self.cx)
        elif turn_deg == 270:     # stored (u, v) -> upright (v, W - 1 - u)
            turned = (self.fy, self.fx, self.cy, self.width - 1 - self.cx)
        else:
            return (f"{said} (the images' EXIF orientation or the video's display matrix applied): fx and fy swap, "
                    "the principal point turns with the picture")
        values = ", ".join(f"{v:.10g}" for v in turned)
        return (f"{said} (the video's display matrix turns it {turn_deg} degrees clockwise): "
                f"intrinsics = [{values}] at {width}x{height}")


@dataclass(frozen=True)
class PerFrameIntrinsics:
    """One pinhole camera per source frame (a zooming video): {source frame index: KnownIntrinsics}, pixels at
    the source resolution, pixel centres at integers. The table may cover more frames than are decoded; every
    decoded one needs its row (`check_covers`, `camera_for`)."""

    cameras: dict[int, KnownIntrinsics]
    origin: str                        # the file's path, for messages
    warnings: tuple[str, ...] = ()
    width: int | None = None           # a per-frame table declares no image size
    height: int | None = None

    def camera_for(self, source_index: int) -> KnownIntrinsics:
        """Source frame `source_index`'s camera; CalibrationError (one line naming the frame and the file)
        when the table has no row for it."""
        camera = self.cameras.get(source_index)
        if camera is None:
            raise CalibrationError(self._no_row([source_index]))
        return camera

    def check_covers(self, source_indices) -> None:
        """CalibrationError naming the first frame among `source_indices` that has no row."""
        missing = [i for i in source_indices if i not in self.cameras]
        if missing:
            raise CalibrationError(self._no_row(missing))

    def _no_row(self, missing: list[int]) -> str:
        more = f" (and {len(missing) - 1} more decoded frames)" if len(missing) > 1 else ""
        return (f"{self.origin}: no row for frame {missing[0]}{more}; a per-frame table needs a row "
                f"(frame,fx,fy,cx,cy) for every decoded source frame (frame: its index in the video or the "
                f"folder's order; {len(self.cameras)} rows, frames {min(self.cameras)} to {max(self.cameras)})")

    def check_frame(self, width: int, height: int, where: str = "the input's frames",
                    source_indices=None, turn_deg: int | None = None) -> None:
        """Each row's camera (those of `source_indices` where given) against a `width` x `height` frame."""
        for i in sorted(self.cameras) if source_indices is None else source_indices:
            self.camera_for(i).check_frame(width, height, f"frame {i} of {where}", turn_deg)

    def record(self) -> dict:
        """What identifies the cameras (the decode stage's key): the rows' values, as a digest."""
        import hashlib
        rows = [[i, *(getattr(self.cameras[i], k) for k in PER_FRAME_KEYS[1:])] for i in sorted(self.cameras)]
        digest = hashlib.sha256(json.dumps(rows).encode()).hexdigest()
        return {"per_frame": {"rows": len(rows), "sha256": digest}}


def map_intrinsics(K: np.ndarray, sx: float, sy: float, ox: float, oy: float) -> np.ndarray:
    """The camera K (3 x 3) seen through the pixel map u' = sx u + ox, v' = sy v + oy (a resize, then a
    crop or pad; pixel centres at integers): [[sx fx, 0, sx cx + ox], [0, sy fy, sy cy + oy], [0, 0, 1]]."""
    K = np.asarray(K, dtype=np.float64)
    return np.array([[sx * K[0, 0], 0.0, sx * K[0, 2] + ox], [0.0, sy * K[1, 1], sy * K[1, 2] + oy], [0.0, 0.0, 1.0]])


def unmap_intrinsics(K: np.ndarray, sx: float, sy: float, ox: float, oy: float) -> np.ndarray:
    """The inverse of `map_intrinsics`: the camera of the source image whose pixel map to the model's grid is
    u' = sx u + ox, v' = sy v + oy, from its camera K on that grid: [[fx / sx, 0, (cx - ox) / sx], [0, fy / sy,
    (cy - oy) / sy], [0, 0, 1]]. It describes the whole source image: a crop (negative offset) is undone, the
    principal point moving back by the pixels cropped away, and a pad (positive offset) is removed."""
    K = np.asarray(K, dtype=np.float64)
    return np.array([[K[0, 0] / sx, 0.0, (K[0, 2] - ox) / sx], [0.0, K[1, 1] / sy, (K[1, 2] - oy) / sy],
                     [0.0, 0.0, 1.0]])


def from_values(values, origin: str = "[input] intrinsics") -> KnownIntrinsics:
    """`[fx, fy, cx, cy]`: four numbers, pixels at the source resolution."""
    if (not isinstance(values, (list, tuple)) or len(values) != 4
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)):
        raise CalibrationError(f"{origin} must be four numbers [fx, fy, cx, cy] (pixels at the source resolution), "
                               f"got {values!r}")
    fx, fy, cx, cy = (float(v) for v in values)
    return KnownIntrinsics(fx, fy, cx, cy, origin)


# The 35 mm equivalent focal length (EXIF FocalLengthIn35mmFilm) is the lens that gives the same diagonal field
# of view on a 36 x 24 mm frame (CIPA DC-008): f_px = f35 * image diagonal (px) / 43.27 mm.
FILM_DIAGONAL_MM = math.hypot(36.0, 24.0)
_EXIF_IFD, _ORIENTATION, _FOCAL_35MM = 0x8769, 274, 41989
_FOCAL_MM, _PLANE_X_RES, _PLANE_UNIT = 37386, 41486, 41488
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}         # FocalPlaneResolutionUnit: inch, cm, mm, micrometre


def _exif_camera(path: Path) -> tuple[float, int, int, str]:
    """(focal length in pixels, width, height as the image reader delivers it, how the focal was found)."""
    from PIL import Image
    try:
        with Image.open(path) as im:
            width, height = im.size
            exif = im.getexif()
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read its EXIF ({exc})") from None
    if exif.get(_ORIENTATION) in (5, 6, 7, 8):        # rotated by 90 degrees: OpenCV's reader turns it upright
        width, height = height, width
    sub = exif.get_ifd(_EXIF_IFD)
    f35 = sub.get(_FOCAL_35MM)
    if f35:
        return float(f35) * math.hypot(width, height) / FILM_DIAGONAL_MM, width, height, f"35 mm equivalent {f35} mm"
    focal, res, unit = sub.get(_FOCAL_MM), sub.get(_PLANE_X_RES), sub.get(_PLANE_UNIT, 2)
    if focal and res and unit in _UNIT_MM:
        # Pixels per unit of the sensor at the photo's full resolution: right only for an unresized photo.
        return float(focal) * float(res) / _UNIT_MM[unit], width, height, f"focal length {float(focal)} mm"
    raise CalibrationError(f"{path}: no focal length in its EXIF (FocalLengthIn35mmFilm, or FocalLength with "
                           f"FocalPlaneXResolution); [input] intrinsics = \"exif\" needs it in every photo: give "
                           f"intrinsics = [fx, fy, cx, cy] or an intrinsics_file instead")


def from_exif(paths: list[Path]) -> KnownIntrinsics:
    """One camera for photos that share it, from their EXIF: square pixels, the principal point at the image
    centre (pixel centres at integers: (W - 1) / 2). CalibrationError when a photo has no focal length or
    the photos disagree (a zoom lens, a different camera): one camera fits them all or none."""
    if not paths:
        raise CalibrationError("[input] intrinsics = \"exif\": no photos to read")
    first = _exif_camera(paths[0])
    for path in paths[1:]:
        other = _exif_camera(path)
        if other[1:3] != first[1:3] or not math.isclose(other[0], first[0], rel_tol=1e-9):
            raise CalibrationError(
                f"{path}: its EXIF camera ({other[3]}, {other[1]}x{other[2]}) differs from {paths[0].name}'s "
                f"({first[3]}, {first[1]}x{first[2]}); [input] intrinsics = \"exif\" takes one camera for every "
                f"photo: give each camera's photos a job of their own, or a zoom's focal per photo in a per-frame "
                f"intrinsics_file (frame,fx,fy,cx,cy)")
    f, width, height, how = first
    return KnownIntrinsics(f, f, (width - 1) / 2.0, (height - 1) / 2.0, f"EXIF of {paths[0].parent} ({how})",
                           width=width, height=height)


def read_intrinsics_file(path: str | Path) -> KnownIntrinsics | PerFrameIntrinsics:
    """A calibration file, by its content: JSON (a `.json` file or one that starts with `{` or `[`: an object is
    one camera, a list a per-frame table), a per-frame CSV (a `.csv` file or one whose header starts `frame,`),
    a COLMAP cameras.txt (lines `ID MODEL WIDTH HEIGHT PARAMS...`), or a 3 x 3 matrix of numbers."""
    path = Path(path)
    if not path.exists():
        raise CalibrationError(f"{path}: intrinsics file not found; [input] intrinsics_file names {FILE_KINDS}")
    if not path.is_file():
        raise CalibrationError(f"{path}: is not a file; [input] intrinsics_file names {FILE_KINDS}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read the intrinsics file ({exc}); it must be {FILE_KINDS}") from None
    if path.suffix.lower() == ".json" or text.lstrip()[:1] in ("{", "["):
        return _read_json(path, text)
    lines = [line.split() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise CalibrationError(f"{path}: no camera in the file (only comments or blank lines); it must be {FILE_KINDS}")
    if path.suffix.lower() == ".csv" or lines[0][0].lower().startswith("frame,"):
        return _read_csv(path, text)
    if len(lines[0]) > 1 and not _is_number(lines[0][1]):
        return _read_colmap(path, lines)
    return _read_matrix(path, lines)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_colmap(path: Path, lines: list[list[str]]) -> KnownIntrinsics:
    if len(lines) > 1:
        ids = ", ".join(line[0] for line in lines[:5]) + (", ..." if len(lines) > 5 else "")
        raise CalibrationError(f"{path}: {len(lines)} cameras (ids {ids}); known intrinsics are one camera for the "
                               "whole input: keep the line of the camera that took it (a zoom's cameras go in a "
                               "per-frame CSV frame,fx,fy,cx,cy)")
    camera = lines[0]
    model = camera[1]
    if model not in COLMAP_MODELS:
        raise CalibrationError(f"{path}: camera model {model} is not supported; use one of "
                               f"{', '.join(COLMAP_MODELS)} (undistort the images first for other models)")
    names = COLMAP_MODELS[model]
    if len(camera) != 4 + len(names):
        raise CalibrationError(f"{path}: a {model} camera line is `CAMERA_ID {model} WIDTH HEIGHT "
                               f"{' '.join(n.upper() for n in names)}`, got {len(camera)} fields")
    try:
        width, height = int(camera[2]), int(camera[3])
        params = dict(zip(names, (float(v) for v in camera[4:])))
    except ValueError:
        raise CalibrationError(f"{path}: the camera line `{' '.join(camera)}` holds a value that is not a "
                               "number") from None
    fx = params.get("fx", params.get("f"))
    fy = params.get("fy", params.get("f"))
    warnings = ()
    distortion = {k: params[k] for k in ("k1", "k2", "p1", "p2") if k in params and params[k] != 0.0}
    if distortion:
        listed = ", ".join(f"{k} = {v:g}" for k, v in distortion.items())
        warnings = (f"{path}: the OPENCV camera's distortion ({listed}) is ignored: frames are used as they are, "
                    "with the pinhole part of the camera; undistort the input first where the distortion matters",)
    origin = f"{path} (camera {camera[0]}, {model})"
    return KnownIntrinsics(fx, fy, params["cx"] - 0.5, params["cy"] - 0.5, origin, width, height, warnings)


def _read_matrix(path: Path, lines: list[list[str]]) -> KnownIntrinsics:
    try:
        K = np.array([[float(v) for v in line] for line in lines], dtype=np.float64)
    except ValueError:
        raise CalibrationError(f"{path}: not {FILE_KINDS} (a value is not a number)") from None
    if K.shape != (3, 3):
        raise CalibrationError(f"{path}: a matrix file holds 3 rows of 3 numbers (fx 0 cx / 0 fy cy / 0 0 1), "
                               f"got {len(lines)} rows of {', '.join(str(len(line)) for line in lines)}")
    if not np.isfinite(K).all():
        raise CalibrationError(f"{path}: the matrix holds a NaN or an infinity")
    if K[2, 2] == 0 or abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or np.any(np.abs(K[[1, 2, 2], [0, 0, 1]]) > 1e-12):
        raise CalibrationError(f"{path}: not a pinhole camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (skew "
                               "or a non-zero lower row); give one without skew")
    K = K / K[2, 2]
    return KnownIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], str(path))


def _read_json(path: Path, text: str) -> KnownIntrinsics:
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise CalibrationError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(data, list):
        return _per_frame(path, data, "JSON list item")
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: the JSON must be an object with fx, fy, cx, cy (pixels at the source "
                               "resolution) or a list of objects with frame, fx, fy, cx, cy (one per frame)")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise CalibrationError(f"{path}: missing {', '.join(missing)}; the JSON object needs fx, fy, cx, cy (pixels "
                               "at the source resolution, pixel centres at integers) and optionally width, height")
    values = []
    for key in ("fx", "fy", "cx", "cy"):
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise CalibrationError(f"{path}: {key} must be a number, got {v!r}")
        values.append(float(v))
    size = [data.get(k) for k in ("width", "height")]
    if any(v is not None for v in size):
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in size):
            raise CalibrationError(f"{path}: width and height must both be whole numbers of pixels, got {size}")
    else:
        size = [None, None]
    return KnownIntrinsics(*values, str(path), size[0], size[1])


def _read_csv(path: Path, text: str) -> PerFrameIntrinsics:
    """A per-frame table: the header `frame,fx,fy,cx,cy` (any order), then a row per source frame."""
    import csv
    rows = [r for r in csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#"))]
    header = [c.strip() for c in rows[0]]
    if sorted(header) != sorted(PER_FRAME_KEYS):
        raise CalibrationError(f"{path}: a per-frame CSV's header is `{','.join(PER_FRAME_KEYS)}` (frame: the source "
                               f"frame index; pixels at the source resolution), got `{','.join(header)}`")
    items = []
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise CalibrationError(f"{path}: row {line} has {len(row)} fields, the header {len(header)}")
        item: dict = {}
        for key, cell in zip(header, row):
            try:
                item[key] = int(cell) if key == "frame" else float(cell)
            except ValueError:
                what = "a whole source frame index" if key == "frame" else "a number"
                raise CalibrationError(f"{path}: row {line}: {key} = {cell.strip()!r} is not {what}") from None
        items.append(item)
    return _per_frame(path, items, "row", first=2)


def _per_frame(path: Path, items: list, what: str, first: int = 1) -> PerFrameIntrinsics:
    """The rows of a per-frame table (dicts with frame, fx, fy, cx, cy) -> PerFrameIntrinsics."""
    if not items:
        raise CalibrationError(f"{path}: a per-frame table with no rows; it needs one per decoded source frame")
    cameras: dict[int, KnownIntrinsics] = {}
    for n, item in enumerate(items, start=first):
        if not isinstance(item, dict) or any(k not in item for k in PER_FRAME_KEYS):
            raise CalibrationError(f"{path}: {what} {n} must have {', '.join(PER_FRAME_KEYS)} (frame: the source "
                                   f"frame index; pixels at the source resolution), got {item!r}")
        frame = item["frame"]
        if isinstance(frame, bool) or not isinstance(frame, int) or frame < 0:
            raise CalibrationError(f"{path}: {what} {n}: frame = {frame!r} must be a source frame index (0, 1, ...)")
        values = [item[k] for k in PER_FRAME_KEYS[1:]]
        for key, v in zip(PER_FRAME_KEYS[1:], values):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise CalibrationError(f"{path}: {what} {n} (frame {frame}): {key} must be a number, got {v!r}")
        if frame in cameras:
            raise CalibrationError(f"{path}: frame {frame} has two rows; give each source frame one")
        cameras[frame] = KnownIntrinsics(*values, f"{path} (frame {frame})")
    return PerFrameIntrinsics(cameras, str(path))


__all__ = ["COLMAP_MODELS", "CalibrationError", "KnownIntrinsics", "PER_FRAME_KEYS", "PerFrameIntrinsics",
           "from_values", "map_intrinsics", "read_intrinsics_file", "unmap_intrinsics"]
