"""Per-frame GHOST signals, computed once per frame from the model's own outputs (GHOST.md "Per-frame signals").

Two floats and three N_p-vectors per frame, never full-resolution maps. Kept in one dense table indexed by
frame so a layer's eviction can gather them for all of its positions in one vectorised step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ghost_pipe.model.device import as_float64


@dataclass
class FrameSignals:
    s_cam: float                 # pose change to the previous frame (paper eq. for s_cam)
    s_geo: float                 # variance of the depth-gradient magnitude
    s_sal: torch.Tensor          # [N_p] feature saliency of each patch (row-major)
    conf_depth: torch.Tensor     # [N_p] depth confidence mapped to [0, 1], pooled per patch
    conf_points: torch.Tensor    # [N_p] point confidence mapped to [0, 1], pooled per patch


def _forward_diff(x: torch.Tensor, dim: int) -> torch.Tensor:
    """x[i+1] - x[i] along `dim`, replicate-padded at the end (so the last row/column differs by 0)."""
    n = x.shape[dim]
    nxt = torch.cat([x.narrow(dim, 1, n - 1), x.narrow(dim, n - 1, 1)], dim=dim)
    return nxt - x


def pose_change(pose_enc: torch.Tensor, prev_pose_enc: torch.Tensor | None) -> float:
    """s_cam(t) = ||T_t - T_{t-1}||_2 + 1 - |q_t . q_{t-1}| with unit quaternions; s_cam(0) = 0."""
    if prev_pose_enc is None:
        return 0.0
    t1, t0 = as_float64(pose_enc[:3]), as_float64(prev_pose_enc[:3])
    q1 = F.normalize(as_float64(pose_enc[3:7]), dim=0)
    q0 = F.normalize(as_float64(prev_pose_enc[3:7]), dim=0)
    return float(torch.linalg.vector_norm(t1 - t0) + 1.0 - torch.abs(torch.dot(q1, q0)))


def depth_gradient_variance(depth: torch.Tensor) -> float:
    """s_geo(t) = Var(||grad d_t||): forward differences, replicate-padded, population variance over pixels."""
    d = as_float64(depth)
    mag = torch.sqrt(_forward_diff(d, 1) ** 2 + _forward_diff(d, 0) ** 2)
    return float(mag.var(unbiased=False))


def patch_saliency(patch_tokens: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
    """s_sal(t, p) = sqrt(||dx F||^2 + ||dy F||^2) on the patch grid of the patch encoder's normalised tokens (DINOv2, or the demo preset's conv encoder). -> [N_p]."""
    f = patch_tokens.float().reshape(grid_h, grid_w, -1)
    dx = _forward_diff(f, 1).pow(2).sum(-1)
    dy = _forward_diff(f, 0).pow(2).sum(-1)
    return torch.sqrt(dx + dy).reshape(-1)


def pooled_confidence(conf: torch.Tensor, grid_h: int, grid_w: int) -> torch.Tensor:
    """c = 1 + exp(x) -> c01 = 1 - 1/c (= sigmoid(x)), averaged over each patch. -> [N_p]."""
    c01 = 1.0 - 1.0 / conf.float()
    return F.adaptive_avg_pool2d(c01[None, None], (grid_h, grid_w)).reshape(-1)


def compute_frame_signals(out, prev_pose_enc: torch.Tensor | None) -> FrameSignals:
    """All five signals of one frame from its StepOutput (token grid from its patch size)."""
    H, W = out.depth.shape
    gh, gw = H // out.patch_size, W // out.patch_size
    return FrameSignals(
        s_cam=pose_change(out.pose_enc, prev_pose_enc),
        s_geo=depth_gradient_variance(out.depth),
        s_sal=patch_saliency(out.patch_tokens, gh, gw),
        conf_depth=pooled_confidence(out.depth_conf, gh, gw),
        conf_points=pooled_confidence(out.points_conf, gh, gw),
    )


class SignalTable:
    """Signals of the frames that still have retained positions, rows sorted by frame index.

    `table[frame]` gives a FrameSignals; `rows(frames)` maps a tensor of frame indices to row numbers for
    vectorised gathers. Rows of frames no layer retains any more are dropped (`retain`).
    """

    FIELDS = ("s_cam", "s_geo", "s_sal", "conf_depth", "conf_points")

    def __init__(self, num_patches: int = 0, device: torch.device | str = "cpu") -> None:
        self.num_patches = num_patches
        self.device = torch.device(device)
        self.count = 0
        self._frame = torch.empty(0, dtype=torch.long, device=self.device)
        self._scalars = torch.empty(0, 2, dtype=torch.float32, device=self.device)                # s_cam, s_geo
        self._patches = torch.empty(0, 3, num_patches, dtype=torch.float32, device=self.device)   # sal, cd, cp

    # -- mapping-like reads --
    @property
    def frames(self) -> torch.Tensor:
        return self._frame[: self.count]

    def __len__(self) -> int:
        return self.count

    def __contains__(self, frame: int) -> bool:
        return bool((self.frames == frame).any())

    def __getitem__(self, frame: int) -> FrameSignals:
        hit = (self.frames == frame).nonzero()
        if hit.numel() == 0:
            raise KeyError(frame)
        r = int(hit[0, 0])
        return FrameSignals(float(self._scalars[r, 0]), float(self._scalars[r, 1]),
                            self._patches[r, 0].clone(), self._patches[r, 1].clone(), self._patches[r, 2].clone())

    def rows(self, frames: torch.Tensor) -> torch.Tensor:
        return torch.searchsorted(self.frames, frames.to(self.device))

    @property
    def s_cam(self) -> torch.Tensor:
        return self._scalars[: self.count, 0]

    @property
    def s_geo(self) -> torch.Tensor:
        return self._scalars[: self.count, 1]

    @property
    def patches(self) -> torch.Tensor:
        """[rows, 3, N_p]: saliency, depth confidence, point confidence."""
        return self._patches[: self.count]

    # -- writes --
    def add(self, frame: int, sig: FrameSignals) -> None:
        if self.count and frame <= int(self._frame[self.count - 1]):
            raise ValueError(f"signals must be added in frame order (got {frame} after {int(self._frame[self.count - 1])})")
        if self.num_patches == 0 and self.count == 0:
            self.num_patches = sig.s_sal.numel()
            self._patches = torch.empty(0, 3, self.num_patches, device=self.device)
        if self.count == self._frame.shape[0]:
            cap = max(16, 2 * self.count)   # geometric growth: no per-frame copy of the table
            self._frame = _grow(self._frame, cap)
            self._scalars = _grow(self._scalars, cap)
            self._patches = _grow(self._patches, cap)
        r = self.count
        self._frame[r] = frame
        self._scalars[r, 0], self._scalars[r, 1] = sig.s_cam, sig.s_geo
        self._patches[r] = torch.stack([sig.s_sal, sig.conf_depth, sig.conf_points]).to(self.device, torch.float32)
        self.count += 1

    def retain(self, keep_mask_by_frame: torch.Tensor) -> None:
        """Keep the rows whose frame is True in `keep_mask_by_frame` ([frames_seen] bool)."""
        keep = keep_mask_by_frame.to(self.device)[self.frames]
        n = int(keep.sum())
        if n == self.count:
            return
        idx = keep.nonzero().squeeze(1)
        self._frame[:n] = self._frame[idx]
        self._scalars[:n] = self._scalars[idx]
        self._patches[:n] = self._patches[idx]
        self.count = n

    def state_dict(self) -> dict:
        return {"frame": self.frames.cpu().clone(), "scalars": self._scalars[: self.count].cpu().clone(),
                "patches": self.patches.cpu().clone(), "num_patches": self.num_patches}

    def load_state_dict(self, sd: dict) -> None:
        self.num_patches = int(sd["num_patches"])
        self._frame = sd["frame"].to(self.device, torch.long).clone()
        self._scalars = sd["scalars"].to(self.device, torch.float32).clone()
        self._patches = sd["patches"].to(self.device, torch.float32).clone().reshape(-1, 3, self.num_patches)
        self.count = self._frame.shape[0]


def _grow(t: torch.Tensor, cap: int) -> torch.Tensor:
    out = torch.empty((cap,) + tuple(t.shape[1:]), dtype=t.dtype, device=t.device)
    out[: t.shape[0]] = t
    return out
