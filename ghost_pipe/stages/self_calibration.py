"""One pinhole for a whole video, self-calibrated from the video: the focal length whose photometric residual,
after aligning sampled frame pairs with the model's depth (stages/rgbd_alignment.py), is least.

Why it works: the warp of a frame pair through depth and a rigid motion is only consistent for the right
focal length (a rotation moves a pixel by f tan(angle), a translation by f t / Z); with a wrong one no
motion explains every pixel and the residual after alignment rises both ways (spec/TRACKING.md: 0.0141 at
the true 103.4 px of the demo, 0.0197 at 60 px, 0.0185 at 150 px).

The focal is searched in the source's pixels (fx = fy there: square pixels), with the principal point at the
source image's centre, and seen on the model's grid through the decode's pixel map (datasets/calibration
.map_intrinsics), whose x and y scales differ when the decode crops: the camera a user gets back is the
video's own. Coarse to fine: a log-spaced grid over a horizontal field of view of `FOV_RANGE_DEG` with the
model's own median focal added, then a golden-section search between the best grid point's neighbours.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ghost_pipe.datasets.calibration import map_intrinsics
from ghost_pipe.stages import rgbd_alignment
from ghost_pipe.stages.rgbd_alignment import AlignFrame

FOV_RANGE_DEG = (20.0, 120.0)     # horizontal field of view searched: a long lens to a wide action camera
# 18 focals tried in all (~1.5 s on the demo's 8 pairs, AMD EPYC): within the track stage's budget of 15 % of
# the stream's time. Measured on the demo: 15 + 10 steps on 12 pairs 4 frames apart found the same focal to
# 1 % (301.9 against 301.2 px) in twice the time.
COARSE_STEPS = 10                 # log-spaced: about 20 % apart in focal over that range
FINE_STEPS = 8                    # golden-section steps: the bracket shrinks to 0.618^8 (~2 %) of two grid steps


@dataclass(frozen=True)
class SourceGrid:
    """The source image and its pixel map to the model's grid (u' = sx u + ox, v' = sy v + oy)."""

    width: int
    height: int
    sx: float
    sy: float
    ox: float
    oy: float

    def source_matrix(self, focal: float) -> np.ndarray:
        """The source camera of focal `focal` (pixels), principal point at the image centre (pixel centres at
        integers, as the model's and the synthetic renderer's W/2, H/2)."""
        return np.array([[focal, 0.0, self.width / 2.0], [0.0, focal, self.height / 2.0], [0.0, 0.0, 1.0]])

    def model_matrix(self, focal: float) -> np.ndarray:
        return map_intrinsics(self.source_matrix(focal), self.sx, self.sy, self.ox, self.oy)

    def focal_of_fov(self, fov_deg: float) -> float:
        return self.width / 2.0 / math.tan(math.radians(fov_deg) / 2.0)

    def fov_of_focal(self, focal: float) -> float:
        return math.degrees(2.0 * math.atan(self.width / 2.0 / focal))


@dataclass
class Calibration:
    """The focal found (source pixels), its field of view, and every focal tried with its residual."""

    focal: float
    fov_deg: float
    residual: float
    curve: list[tuple[float, float]] = field(default_factory=list)     # (focal, mean residual), by focal
    pairs: list[tuple[int, int]] = field(default_factory=list)
    model_focal: float = math.nan

    def contrast(self) -> float:
        """How much worse the best focal at least twice or at most half the one found explains the pairs
        (residual ratio - 1): 0.66 and 0.71 on the demo's and the bench's rooms, 0.15 on a 2,000-frame
        figure-eight walkthrough whose focal came out 60 % short. Below FLAT_CONTRAST the curve is flat."""
        far = [r for f, r in self.curve if f >= 2.0 * self.focal or f <= 0.5 * self.focal]
        return float(min(far) / self.residual - 1.0) if far and self.residual > 0 else math.nan

    def record(self) -> dict:
        return {"method": "self-calibrated (least photometric residual after alignment)",
                "focal_px": self.focal, "fov_deg": self.fov_deg, "residual": self.residual,
                "contrast": self.contrast(),
                "model_median_focal_px": self.model_focal, "pairs": [list(p) for p in self.pairs],
                "curve": [{"focal_px": f, "residual": r} for f, r in sorted(self.curve)]}


# A curve whose focal found explains the pairs less than this much better than focals twice or half as long
# says little: the depth does not tell the focal (Calibration.contrast).
FLAT_CONTRAST = 0.3


def pair_residual(pairs: Sequence[tuple[AlignFrame, AlignFrame]], K: np.ndarray) -> float:
    """The mean photometric residual of the pairs, each aligned from the identity with camera K."""
    values = []
    for source, target in pairs:
        motion, _ = rgbd_alignment.align(source, target, K, np.eye(4))
        edge = rgbd_alignment.check(source, target, K, motion)
        if math.isfinite(edge.residual):
            values.append(edge.residual)
    return float(np.mean(values)) if values else math.inf


def calibrate(pairs: Sequence[tuple[AlignFrame, AlignFrame]], grid: SourceGrid, model_focal: float | None = None,
              on_step: Callable[[], None] = lambda: None) -> Calibration:
    """The source focal length minimising `pair_residual` (module docstring); `on_step` after each focal tried."""
    tried: dict[float, float] = {}

    def residual(focal: float) -> float:
        key = round(float(focal), 6)
        if key not in tried:
            tried[key] = pair_residual(pairs, grid.model_matrix(key))
            on_step()
        return tried[key]

    wide, narrow = grid.focal_of_fov(FOV_RANGE_DEG[1]), grid.focal_of_fov(FOV_RANGE_DEG[0])
    coarse = list(np.geomspace(wide, narrow, COARSE_STEPS))
    if model_focal is not None and math.isfinite(model_focal) and wide < model_focal < narrow:
        coarse = sorted(coarse + [float(model_focal)])
    values = [residual(f) for f in coarse]
    best = int(np.argmin(values))
    lo, hi = coarse[max(best - 1, 0)], coarse[min(best + 1, len(coarse) - 1)]
    # Golden-section search on log focal between the best grid point's neighbours.
    a, b = math.log(lo), math.log(hi)
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    for _ in range(FINE_STEPS):
        if residual(math.exp(c)) <= residual(math.exp(d)):
            b, d = d, c
            c = b - ratio * (b - a)
        else:
            a, c = c, d
            d = a + ratio * (b - a)
    focal = min(tried, key=lambda f: (tried[f], f))
    return Calibration(focal=focal, fov_deg=grid.fov_of_focal(focal), residual=tried[focal],
                       curve=sorted(tried.items()), model_focal=float(model_focal) if model_focal else math.nan)


def sample_pairs(n: int, count: int, gap: int) -> list[tuple[int, int]]:
    """`count` frame pairs (i, i + gap) spread evenly over a run of n frames (fewer on a short run)."""
    if n <= gap:
        return [(0, n - 1)] if n > 1 else []
    starts = np.unique(np.linspace(0, n - 1 - gap, min(count, n - gap)).round().astype(int))
    return [(int(i), int(i) + gap) for i in starts]
