"""Synthetic indoor scenes with exact ground truth, rendered by analytic ray casting in torch.

A room (floor, ceiling, four walls) holds boxes (turned about the vertical), spheres and upright
cylinders. Every surface carries a solid procedural texture (a sum of random plane waves plus a
checker), evaluated at the 3D hit point, so a surface patch looks the same from every view and can be
matched across frames; shading is Lambertian from two point lights plus ambient, without shadows.
The camera moves on a smooth closed-form path defined for any frame index, so a trajectory has any
length and any frame can be rendered on its own. Two paths (`PATHS`): "circle" (the default) circles the
room's middle looking ahead along the loop at the walls, one loop every 300-500 frames; "figure8" walks a
figure-eight through the whole room while the gaze turns on its own slow period, so that a long video passes
every place again and again and sees it from other directions each time (the loop closures of a long run).

Everything random is drawn once from `numpy.random.default_rng(seed)`: the same seed gives the same
scene and path. Rendering is plain torch on whatever device is given (rays batched over pixels and
frames), so the training loop can make clips on a GPU with no other dependency.

World frame: metres, y up, floor at y = 0, room centred on x = z = 0. Cameras use OpenCV axes; poses
are camera-from-world. Depth is the camera z of the hit (rays are cast with camera-space direction
((u - cx) / fx, (v - cy) / fy, 1), so the ray parameter t *is* the depth).

`write_scene` stores a scene in the 7-Scenes layout (see `seven_scenes.py`) so that the 7-Scenes reader,
and with it the evaluation path, runs on every test.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ghost_pipe.datasets.frame import Frame, IndexedFrameSource
from ghost_pipe.datasets.geometry import intrinsic_matrix, invert_pose
from ghost_pipe.datasets.image_io import write_depth_png, write_rgb
from ghost_pipe.datasets.point_cloud_files import ply_records, write_ply_header

GENERATOR_VERSION = 1
NUM_ROOM_SURFACES = 6  # 0 floor, 1 ceiling, 2 wall -x, 3 wall +x, 4 wall -z, 5 wall +z
NUM_WAVES = 16  # plane waves per texture
NEAR = 1e-4  # metres: hits closer than this along the ray are ignored
PATH_CLEARANCE = 0.45  # metres between the camera path and any object
CHECKER_CELL = 0.35  # metres, before each surface's texture scale (so 0.22 - 0.58 m)
PATHS = ("circle", "figure8")


@dataclass
class RenderedView:
    """Rendered frames as tensors on the scene's device; a leading T dimension for clips."""

    rgb: torch.Tensor  # float32 (T,) H x W x 3 in [0, 1]
    depth: torch.Tensor  # float32 (T,) H x W, metres (camera z)
    points: torch.Tensor  # float32 (T,) H x W x 3, world frame
    normals: torch.Tensor  # float32 (T,) H x W x 3, world frame, facing the camera
    surface: torch.Tensor  # int64 (T,) H x W, which surface each pixel sees (0-5 room, then objects)
    cam_from_world: torch.Tensor  # float32 (T,) 4 x 4
    intrinsic: torch.Tensor  # float32 3 x 3


class SyntheticScene:
    """A random room, its objects, materials, lights and camera path, all fixed by `seed`."""

    def __init__(
        self,
        seed: int = 0,
        *,
        width: int = 518,
        height: int = 392,
        focal: float | None = None,
        device: str | torch.device = "cpu",
        path: str = "circle",
    ) -> None:
        if width < 2 or height < 2:
            raise ValueError(f"image size must be at least 2 x 2, got {width} x {height}")
        if path not in PATHS:
            raise ValueError(f"unknown camera path {path!r}; paths: {', '.join(PATHS)}")
        self.seed = seed
        self.path_kind = path
        self.width, self.height = width, height
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: CUDA is not available in this torch build or machine")
        if self.device.type == "mps" and not torch.backends.mps.is_available():
            raise ValueError(f"device {device!r}: MPS is not available on this machine")
        # Default: 7-Scenes' field of view (f = 525 at 640 px wide), so 640 x 480 matches it exactly.
        focal = 525.0 * width / 640.0 if focal is None else focal
        self.intrinsic = intrinsic_matrix(focal, focal, width / 2.0, height / 2.0)
        rng = np.random.default_rng(seed)
        self._make_room(rng)
        self._make_path(rng)
        self._make_objects(rng)
        self._make_materials(rng)
        self._make_lights(rng)
        self._pixel_directions = self._camera_directions()
        self._precompute()

    # ------------------------------------------------------------------ scene construction
    def _make_room(self, rng: np.random.Generator) -> None:
        # Rooms stay under 6.5 m so every depth is below the 10 m cut of the 7-Scenes loader.
        self.room_size = np.array([rng.uniform(4.0, 6.5), rng.uniform(2.6, 3.2), rng.uniform(4.0, 6.5)])

    def _make_path(self, rng: np.random.Generator) -> None:
        lx, _, lz = self.room_size
        self.path = {
            "axis_x": 0.18 * lx, "axis_z": 0.18 * lz,  # ellipse the camera circles on
            "direction": float(rng.choice([-1.0, 1.0])),
            "phase": rng.uniform(0, 2 * math.pi),
            "omega": 2 * math.pi / rng.uniform(300.0, 500.0),  # one loop every 300-500 frames
            "radius_phase": rng.uniform(0, 2 * math.pi),
            "height": rng.uniform(1.2, 1.6),
            "height_phase": rng.uniform(0, 2 * math.pi),
            "lead": rng.uniform(0.6, 1.0),  # how far ahead along the loop the camera looks (radians)
            "lead_phase": rng.uniform(0, 2 * math.pi),
            "target_height": rng.uniform(0.6, 1.0),
            "target_phase": rng.uniform(0, 2 * math.pi),
        }
        # The path's radius swings by 22 %, so it stays inside 1.22 x the ellipse axes.
        self._path_outer = 1.22 * np.array([self.path["axis_x"], self.path["axis_z"]])
        self._path_samples = None
        if self.path_kind == "figure8":
            # The same draws as the circle's (one seed, one room and set of objects up to where they must
            # clear the path); the figure-eight spans the room: its lobes reach 0.31 of its length from the
            # centre, and the gaze turns once every 1.6-2.4 laps (incommensurate with the lap).
            self.path.update(axis_x=0.31 * lx, axis_z=0.29 * lz,
                             gaze_omega=self.path["omega"] / (1.6 + 0.8 * ((self.path["lead_phase"] / math.pi) % 1)))
            laps = np.arange(0.0, 2 * math.pi / self.path["omega"] * 3, 2.0)
            self._path_samples = self.world_from_camera(laps)[:, [0, 2], 3]

    def _free_footprint(
        self, rng: np.random.Generator, radius: float, placed: list[tuple[float, float, float]]
    ) -> tuple[float, float] | None:
        """A floor position for an object of footprint `radius`, clear of the path, walls and others."""
        half = self.room_size[[0, 2]] / 2 - radius - 0.02
        for _ in range(200):
            x, z = rng.uniform(-half, half)
            if self._path_samples is not None:
                # Clear of every place the figure-eight passes (sampled over three laps, every 2 frames).
                if np.min(np.hypot(self._path_samples[:, 0] - x, self._path_samples[:, 1] - z)) < radius + PATH_CLEARANCE:
                    continue
            else:
                reach = self._path_outer + radius + PATH_CLEARANCE
                if (x / reach[0]) ** 2 + (z / reach[1]) ** 2 < 1.0:
                    continue
            if all(math.hypot(x - px, z - pz) > radius + pr + 0.1 for px, pz, pr in placed):
                placed.append((x, z, radius))
                return x, z
        return None

    def _make_objects(self, rng: np.random.Generator) -> None:
        placed: list[tuple[float, float, float]] = []
        boxes, spheres, cylinders = [], [], []
        for _ in range(rng.integers(3, 6)):
            half = np.array([rng.uniform(0.15, 0.45), rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.45)])
            yaw = rng.uniform(0, math.pi)
            spot = self._free_footprint(rng, float(np.hypot(half[0], half[2])), placed)
            if spot is not None:
                boxes.append((spot[0], half[1], spot[1], *half, yaw))
        for _ in range(rng.integers(2, 4)):
            radius = rng.uniform(0.15, 0.4)
            # Half rest on the floor, half float (within reach of the camera's height band).
            height = radius if rng.random() < 0.5 else rng.uniform(0.5, 1.7)
            spot = self._free_footprint(rng, radius, placed)
            if spot is not None:
                spheres.append((spot[0], height, spot[1], radius))
        for _ in range(rng.integers(2, 4)):
            radius, top = rng.uniform(0.1, 0.3), rng.uniform(0.4, 1.9)
            spot = self._free_footprint(rng, radius, placed)
            if spot is not None:
                cylinders.append((spot[0], spot[1], radius, 0.0, top))
        as_tensor = lambda rows, width: torch.tensor(  # noqa: E731
            np.array(rows, dtype=np.float64).reshape(-1, width), dtype=torch.float32, device=self.device
        )
        box = as_tensor(boxes, 7)
        self.box_centers, self.box_half, yaw = box[:, 0:3], box[:, 3:6], box[:, 6]
        cos, sin, zero, one = torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw), torch.ones_like(yaw)
        # Columns are the box's local axes in world coordinates (a turn about y).
        self.box_rotations = torch.stack(
            [torch.stack([cos, zero, -sin], -1), torch.stack([zero, one, zero], -1), torch.stack([sin, zero, cos], -1)],
            dim=-1,
        )
        sphere = as_tensor(spheres, 4)
        self.sphere_centers, self.sphere_radii = sphere[:, 0:3], sphere[:, 3]
        cylinder = as_tensor(cylinders, 5)
        self.cylinder_centers, self.cylinder_radii = cylinder[:, 0:2], cylinder[:, 2]
        self.cylinder_spans = cylinder[:, 3:5]
        self.num_surfaces = NUM_ROOM_SURFACES + len(boxes) + len(spheres) + len(cylinders)

    def _make_materials(self, rng: np.random.Generator) -> None:
        m = self.num_surfaces
        to_device = lambda a: torch.tensor(a, dtype=torch.float32, device=self.device)  # noqa: E731
        color_a = rng.uniform(0.35, 0.95, size=(m, 3))
        # The second colour is a darker, shifted copy: a luminance contrast of about 3:1 or more.
        color_b = np.clip(color_a * rng.uniform(0.1, 0.35, size=(m, 1)) + rng.uniform(0.0, 0.08, size=(m, 3)), 0, 1)
        self.color_a, self.color_b = to_device(color_a), to_device(color_b)
        directions = rng.normal(size=(NUM_WAVES, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        # Log-spaced (jittered) from 1 to 40 cycles per metre: blotches down to a few pixels at 2-3 m.
        frequencies = np.exp(np.linspace(np.log(1.0), np.log(40.0), NUM_WAVES) + rng.uniform(-0.1, 0.1, NUM_WAVES))
        self.wave_vectors = to_device((2 * math.pi * frequencies[:, None] * directions).T)  # 3 x K
        amplitudes = frequencies**-0.15  # nearly flat spectrum, so fine detail is not drowned
        self.wave_amplitudes = to_device(amplitudes / np.sqrt((amplitudes**2).sum() / 2))  # unit variance
        self.texture_scale = to_device(rng.uniform(0.6, 1.6, size=m))
        self.texture_offset = to_device(rng.uniform(-50.0, 50.0, size=(m, 3)))  # decorrelates surfaces
        self.checker_strength = to_device(rng.uniform(0.1, 0.5, size=m))
        # Packed so that shading gathers each pixel's material once: M x 11.
        self._materials = torch.cat([self.color_a, self.color_b, self.texture_scale[:, None], self.texture_offset,
                                     self.checker_strength[:, None]], dim=1)

    def _make_lights(self, rng: np.random.Generator) -> None:
        lx, ly, lz = self.room_size
        positions = [(sx * rng.uniform(0.1, 0.3) * lx, ly - 0.25, sz * rng.uniform(0.1, 0.3) * lz)
                     for sx, sz in ((-1, -1), (1, 1))]
        self.light_positions = torch.tensor(positions, dtype=torch.float32, device=self.device)
        self.light_powers = torch.tensor(rng.uniform(0.5, 0.8, size=2), dtype=torch.float32, device=self.device)
        self.ambient = 0.25

    def _precompute(self) -> None:
        """Constant tensors the ray caster uses on every call."""
        lx, ly, lz = self.room_size
        as_tensor = lambda a: torch.tensor(a, dtype=torch.float32, device=self.device)  # noqa: E731
        self._room_lower = as_tensor([-lx / 2, 0.0, -lz / 2])
        self._room_upper = as_tensor([lx / 2, ly, lz / 2])
        self._room_surface_base = torch.tensor([2, 0, 4], device=self.device)
        self._room_normals = as_tensor([[0, 1, 0], [0, -1, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1], [0, 0, -1]])
        # Bounding spheres of the objects (boxes, spheres, cylinders in that order) for view culling.
        numpy = lambda t: t.cpu().numpy().astype(np.float64)  # noqa: E731
        spans = numpy(self.cylinder_spans)
        cylinder_centers = numpy(self.cylinder_centers)
        self._bounds_center = np.concatenate([
            numpy(self.box_centers), numpy(self.sphere_centers),
            np.stack([cylinder_centers[:, 0], spans.mean(axis=1), cylinder_centers[:, 1]], -1),
        ])
        self._bounds_radius = np.concatenate([
            np.linalg.norm(numpy(self.box_half), axis=1), numpy(self.sphere_radii),
            np.hypot(numpy(self.cylinder_radii), (spans[:, 1] - spans[:, 0]) / 2),
        ]) * 1.01 + 1e-3
        # Inward unit normals of the four side planes of the view frustum (through the camera centre).
        k = self.intrinsic
        x_min, x_max = (-0.5 - k[0, 2]) / k[0, 0], (self.width - 0.5 - k[0, 2]) / k[0, 0]
        y_min, y_max = (-0.5 - k[1, 2]) / k[1, 1], (self.height - 0.5 - k[1, 2]) / k[1, 1]
        planes = np.array([[1, 0, -x_min], [-1, 0, x_max], [0, 1, -y_min], [0, -1, y_max]], dtype=np.float64)
        self._frustum_normals = planes / np.linalg.norm(planes, axis=1, keepdims=True)
        self._direction_norm2 = (self._pixel_directions**2).sum(-1, keepdim=True)

    def _camera_directions(self) -> torch.Tensor:
        k = self.intrinsic
        v, u = torch.meshgrid(
            torch.arange(self.height, dtype=torch.float32, device=self.device),
            torch.arange(self.width, dtype=torch.float32, device=self.device),
            indexing="ij",
        )
        return torch.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], torch.ones_like(u)], -1).reshape(-1, 3)

    # ------------------------------------------------------------------ camera path
    def world_from_camera(self, frame_indices: np.ndarray | int) -> np.ndarray:
        """Camera-to-world poses (T x 4 x 4, float64) of the path at the given frame indices."""
        i = np.atleast_1d(np.asarray(frame_indices, dtype=np.float64))
        if self.path_kind == "figure8":
            return self._figure8(i)
        p = self.path
        omega = p["omega"]
        # Incommensurate slow sinusoids: smooth (C-infinity) and never exactly repeating.
        angle = p["phase"] + p["direction"] * omega * i
        radius = 1.0 + 0.22 * np.sin(0.37 * omega * i + p["radius_phase"])
        position = np.stack([
            p["axis_x"] * radius * np.cos(angle),
            p["height"] + 0.12 * np.sin(0.53 * omega * i + p["height_phase"]),
            p["axis_z"] * radius * np.sin(angle),
        ], -1)
        look = angle + p["direction"] * (p["lead"] + 0.35 * np.sin(0.71 * omega * i + p["lead_phase"]))
        lx, _, lz = self.room_size
        target = np.stack([
            0.42 * lx * np.cos(look),
            p["target_height"] + 0.3 * np.sin(0.29 * omega * i + p["target_phase"]),
            0.42 * lz * np.sin(look),
        ], -1)
        return self._look_at(position, target)

    def _figure8(self, i: np.ndarray) -> np.ndarray:
        """The figure-eight (x = a cos u, z = b sin 2u: a lemniscate of Gerono) through the room, its size
        breathing by 10 %, the camera's height as the circle's; the gaze yaws on its own slow
        period, with a wobble, so each pass of a place looks another way."""
        p = self.path
        omega = p["omega"]
        u = p["phase"] + p["direction"] * omega * i
        size = 1.0 + 0.1 * np.sin(0.37 * omega * i + p["radius_phase"])
        position = np.stack([
            p["axis_x"] * size * np.cos(u),
            p["height"] + 0.12 * np.sin(0.53 * omega * i + p["height_phase"]),
            p["axis_z"] * size * np.sin(2 * u),
        ], -1)
        yaw = p["lead_phase"] + p["direction"] * p["gaze_omega"] * i + 0.4 * np.sin(0.71 * omega * i + p["lead_phase"])
        target = position + np.stack([
            2.0 * np.cos(yaw),
            p["target_height"] - position[:, 1] + 0.3 * np.sin(0.29 * omega * i + p["target_phase"]),
            2.0 * np.sin(yaw),
        ], -1)
        return self._look_at(position, target)

    @staticmethod
    def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
        forward = target - position
        forward /= np.linalg.norm(forward, axis=-1, keepdims=True)
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
        right /= np.linalg.norm(right, axis=-1, keepdims=True)
        down = np.cross(forward, right)  # right x down = forward: a right-handed OpenCV camera
        poses = np.zeros((len(position), 4, 4))
        poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3] = right, down, forward, position
        poses[:, 3, 3] = 1.0
        return poses

    def cam_from_world(self, frame_indices: np.ndarray | int) -> np.ndarray:
        """Camera-from-world poses (T x 4 x 4, float64)."""
        return invert_poses(self.world_from_camera(frame_indices))

    # ------------------------------------------------------------------ rendering
    @torch.inference_mode()
    def render(self, frame_index: int) -> RenderedView:
        """One frame (no leading T dimension)."""
        clip = self._render_batch(np.array([frame_index]))
        return RenderedView(**{name: (value[0] if name != "intrinsic" else value)
                               for name, value in vars(clip).items()})

    @torch.inference_mode()
    def render_clip(
        self, start: int, num_frames: int, *, stride: int = 1, frames_per_batch: int | None = None
    ) -> RenderedView:
        """Frames start, start + stride, ...: tensors with a leading T dimension.

        `frames_per_batch` bounds how many frames are ray-cast together (default: all on a GPU, where
        batching pays, and 1 on a CPU, where it only costs memory).
        """
        indices = start + stride * np.arange(num_frames)
        if frames_per_batch is None:
            frames_per_batch = num_frames if self.device.type != "cpu" else 1
        parts = [self._render_batch(indices[k : k + frames_per_batch])
                 for k in range(0, num_frames, frames_per_batch)]
        stacked = {name: torch.cat([getattr(part, name) for part in parts])
                   for name in ("rgb", "depth", "points", "normals", "surface", "cam_from_world")}
        return RenderedView(**stacked, intrinsic=parts[0].intrinsic)

    def _render_batch(self, frame_indices: np.ndarray) -> RenderedView:
        world_from_cam = self.world_from_camera(frame_indices)
        rotation = torch.tensor(world_from_cam[:, :3, :3], dtype=torch.float32, device=self.device)  # T x 3 x 3
        origins = torch.tensor(world_from_cam[:, None, :3, 3], dtype=torch.float32, device=self.device)  # T x 1 x 3
        directions = torch.einsum("tij,nj->tni", rotation, self._pixel_directions)  # T x N x 3
        depth, surface = self._cast(origins, directions, self._visible_objects(invert_poses(world_from_cam)))
        points = origins + depth[..., None] * directions
        normals = self._normals(points, surface, directions)
        rgb = self._shade(points, normals, surface)
        t, h, w = len(frame_indices), self.height, self.width
        cam_from_world = torch.tensor(invert_poses(world_from_cam), dtype=torch.float32, device=self.device)
        return RenderedView(
            rgb=rgb.reshape(t, h, w, 3), depth=depth.reshape(t, h, w), points=points.reshape(t, h, w, 3),
            normals=normals.reshape(t, h, w, 3), surface=surface.reshape(t, h, w),
            cam_from_world=cam_from_world,
            intrinsic=torch.tensor(self.intrinsic, dtype=torch.float32, device=self.device),
        )

    def _cast(
        self, o: torch.Tensor, d: torch.Tensor, visible: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest hit t (T x N) and surface id of rays o + t d (o: T x 1 x 3, d: T x N x 3).

        Divisions by a zero direction component give +-inf, which the slab tests below handle as
        "never crosses this pair of planes", so no special cases are needed.
        """
        inverse = 1.0 / d
        # Room, seen from inside: the exit point of the box [-L/2, L/2] x [0, Ly] x [-L/2, L/2].
        t_axis = torch.maximum((self._room_lower - o) * inverse, (self._room_upper - o) * inverse)  # T x N x 3
        t_room, axis = t_axis.min(dim=-1)
        # Surface id: axis x -> walls 2/3, y -> floor 0 / ceiling 1, z -> walls 4/5.
        positive = torch.gather(d, -1, axis[..., None])[..., 0] > 0
        room_surface = self._room_surface_base[axis] + positive.long()
        boxes, spheres, cylinders = visible
        candidates = [t_room[..., None], self._hit_boxes(o, d, boxes), self._hit_spheres(o, d, spheres),
                      self._hit_cylinders(o, d, cylinders)]
        t_min, which = torch.cat(candidates, dim=-1).min(dim=-1)  # over the room and the visible objects
        first_sphere = NUM_ROOM_SURFACES + len(self.box_centers)
        first_cylinder = first_sphere + len(self.sphere_centers)
        candidate_surface = torch.cat([
            torch.zeros(1, dtype=torch.long, device=self.device), NUM_ROOM_SURFACES + boxes,
            first_sphere + spheres, first_cylinder + cylinders,
        ])
        surface = torch.where(which == 0, room_surface, candidate_surface[which])
        return t_min, surface

    def _visible_objects(self, cam_from_world: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Indices of the boxes, spheres and cylinders whose bounding sphere meets some frame's view.

        A ray can only hit what lies inside the view frustum, so the rest need not be ray-cast. The
        sphere-versus-frustum-planes test is conservative: it may keep an invisible object, never drop
        a visible one.
        """
        centers = cam_from_world[:, None, :3, :3] @ self._bounds_center[None, :, :, None]
        centers = centers[..., 0] + cam_from_world[:, None, :3, 3]  # T x O x 3, camera frame
        inside = np.all(centers @ self._frustum_normals.T >= -self._bounds_radius[None, :, None], axis=-1)
        inside &= centers[..., 2] >= -self._bounds_radius
        keep = np.flatnonzero(inside.any(axis=0))
        num_boxes, num_spheres = len(self.box_centers), len(self.sphere_centers)
        as_index = lambda a: torch.as_tensor(a, dtype=torch.long, device=self.device)  # noqa: E731
        return (
            as_index(keep[keep < num_boxes]),
            as_index(keep[(keep >= num_boxes) & (keep < num_boxes + num_spheres)] - num_boxes),
            as_index(keep[keep >= num_boxes + num_spheres] - num_boxes - num_spheres),
        )

    def _hit_boxes(self, o: torch.Tensor, d: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        num_boxes = len(keep)
        if num_boxes == 0:
            return d.new_empty(*d.shape[:2], 0)
        rotations, half = self.box_rotations[keep], self.box_half[keep]
        # Slab test in each box's own frame, local = R^T (x - c); d @ [R_0 | R_1 | ...] does all boxes.
        o_local = torch.einsum("bji,tbj->tbi", rotations, o - self.box_centers[keep])[:, None]  # T x 1 x B x 3
        flat = rotations.permute(1, 0, 2).reshape(3, -1)
        inverse = 1.0 / (d @ flat).reshape(*d.shape[:2], num_boxes, 3)  # T x N x B x 3
        t1 = (-half - o_local) * inverse
        t2 = (half - o_local) * inverse
        near, far = torch.minimum(t1, t2), torch.maximum(t1, t2)
        # Explicit over the three axes: reductions over a length-3 inner dimension are slow on CPUs.
        t_near = torch.maximum(torch.maximum(near[..., 0], near[..., 1]), near[..., 2])
        t_far = torch.minimum(torch.minimum(far[..., 0], far[..., 1]), far[..., 2])
        hit = (t_far >= t_near) & (t_near > NEAR)
        return torch.where(hit, t_near, float("inf"))

    def _hit_spheres(self, o: torch.Tensor, d: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        if len(keep) == 0:
            return d.new_empty(*d.shape[:2], 0)
        oc = o[:, 0, None, :] - self.sphere_centers[keep]  # T x S x 3
        a = self._direction_norm2  # N x 1: rotations keep |d|, so it is the same in every frame
        b = torch.einsum("tni,tsi->tns", d, oc)  # half the linear coefficient
        c = ((oc * oc).sum(-1) - self.sphere_radii[keep] ** 2)[:, None]  # T x 1 x S
        disc = b * b - a * c
        t = (-b - torch.sqrt(disc.clamp(min=0))) / a
        return torch.where((disc >= 0) & (t > NEAR), t, float("inf"))

    def _hit_cylinders(self, o: torch.Tensor, d: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        if len(keep) == 0:
            return d.new_empty(*d.shape[:2], 0)
        oxz = o[:, 0, None, 0::2] - self.cylinder_centers[keep]  # T x C x 2
        dxz = d[..., 0::2]  # T x N x 2 (x and z, a view)
        a = (dxz * dxz).sum(-1, keepdim=True)  # T x N x 1
        b = torch.einsum("tni,tci->tnc", dxz, oxz)
        c = ((oxz * oxz).sum(-1) - self.cylinder_radii[keep] ** 2)[:, None]  # T x 1 x C
        disc = b * b - a * c
        t_side = (-b - torch.sqrt(disc.clamp(min=0))) / a.clamp(min=1e-20)
        oy, dy = o[..., 1:2], d[..., 1:2]
        y_side = oy + t_side * dy
        y0, y1 = self.cylinder_spans[keep, 0], self.cylinder_spans[keep, 1]
        side_hit = (disc >= 0) & (t_side > NEAR) & (y_side >= y0) & (y_side <= y1)
        t = torch.where(side_hit, t_side, float("inf"))
        inverse_dy = 1.0 / dy
        for cap in (y0, y1):
            t_cap = (cap - oy) * inverse_dy  # T x N x C
            # |oxz + t dxz|^2 - r^2 = c + 2 t b + t^2 a, without forming the hit points.
            cap_hit = (t_cap > NEAR) & (c + t_cap * (2 * b + t_cap * a) <= 0) & (t_cap < t)
            t = torch.where(cap_hit, t_cap, t)
        return t

    def _normals(self, p: torch.Tensor, surface: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """Unit normals at hit points p of the given surfaces, turned to face the ray.

        Each object kind is handled only on the pixels that see it (gathered by index), which keeps
        the per-pixel cost close to that of the room alone.
        """
        shape = p.shape
        p, surface, d = p.reshape(-1, 3), surface.reshape(-1), d.reshape(-1, 3)
        normals = self._room_normals[surface.clamp(max=NUM_ROOM_SURFACES - 1)]
        first = NUM_ROOM_SURFACES
        num_boxes, num_spheres = len(self.box_centers), len(self.sphere_centers)
        if num_boxes:
            index = torch.nonzero((surface >= first) & (surface < first + num_boxes)).squeeze(1)
            k = surface[index] - first
            rotation = self.box_rotations[k]  # M x 3 x 3
            local = torch.einsum("mji,mj->mi", rotation, p[index] - self.box_centers[k])
            axis = (local.abs() / self.box_half[k]).argmax(-1, keepdim=True)
            local_normal = torch.zeros_like(local).scatter(-1, axis, torch.sign(torch.gather(local, -1, axis)))
            normals[index] = torch.einsum("mij,mj->mi", rotation, local_normal)
        first += num_boxes
        if num_spheres:
            index = torch.nonzero((surface >= first) & (surface < first + num_spheres)).squeeze(1)
            k = surface[index] - first
            radial = p[index] - self.sphere_centers[k]
            normals[index] = radial / radial.norm(dim=-1, keepdim=True)
        first += num_spheres
        if len(self.cylinder_centers):
            index = torch.nonzero(surface >= first).squeeze(1)
            k = surface[index] - first
            q = p[index]
            radial = q[:, 0::2] - self.cylinder_centers[k]
            radius = self.cylinder_radii[k]
            y0, y1 = self.cylinder_spans[k, 0], self.cylinder_spans[k, 1]
            # Which part was hit: the one whose surface equation the point satisfies best.
            side_error = (radial.norm(dim=-1) - radius).abs()
            top_error, bottom_error = (q[:, 1] - y1).abs(), (q[:, 1] - y0).abs()
            on_side = side_error <= torch.minimum(top_error, bottom_error)
            zero = torch.zeros_like(radius)
            radial = radial / radial.norm(dim=-1, keepdim=True)
            side_normal = torch.stack([radial[:, 0], zero, radial[:, 1]], -1)
            cap_normal = torch.stack([zero, torch.where(top_error < bottom_error, 1.0, -1.0), zero], -1)
            normals[index] = torch.where(on_side[:, None], side_normal, cap_normal)
        # No facing test is needed: the camera is always inside the room (inward normals) and outside
        # every object (outward normals of convex solids), so every normal already faces it.
        return normals.reshape(shape)

    def _shade(self, p: torch.Tensor, n: torch.Tensor, surface: torch.Tensor) -> torch.Tensor:
        """Display RGB in [0, 1]: textured albedo x (ambient + Lambertian point lights), gamma 2.2.

        The texture is solid (a function of the 3D point), so it is consistent across views. Each
        surface sees the shared wave field through its own scale and offset, which makes surfaces look
        different while gathering only four numbers per pixel.
        """
        material = self._materials[surface]  # one gather: colour a, colour b, scale, offset, checker
        color_a, color_b = material[..., 0:3], material[..., 3:6]
        texture_point = p * material[..., 6:7] + material[..., 7:10]
        pattern = torch.sin(texture_point @ self.wave_vectors) @ self.wave_amplitudes  # about unit variance
        cells = torch.floor(texture_point * (1.0 / CHECKER_CELL)).sum(-1)
        checker = torch.remainder(cells, 2.0) - 0.5
        mix = (0.5 + 0.35 * pattern + material[..., 10] * checker).clamp(0.0, 1.0)[..., None]
        albedo = torch.lerp(color_a, color_b, mix)
        # Point lights, all at once: |l - p|^2 = |l|^2 - 2 l.p + |p|^2 and n.(l - p) = n.l - n.p.
        lights = self.light_positions  # L x 3
        distance2 = (lights * lights).sum(-1) - 2 * (p @ lights.T) + (p * p).sum(-1, keepdim=True)
        cosine = ((n @ lights.T - (n * p).sum(-1, keepdim=True)) * distance2.rsqrt()).clamp(min=0.0)
        falloff = self.light_powers * 9.0 / (9.0 + distance2)  # half power at 3 m
        irradiance = self.ambient + (cosine * falloff).sum(-1, keepdim=True)
        return (albedo * irradiance).clamp(0.0, 1.0) ** (1 / 2.2)

    # ------------------------------------------------------------------ ground truth
    def surface_distance(self, points: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Unsigned distance from points (N x 3, world) to the nearest surface of the scene.

        Computed from the primitives' distance functions, independently of the ray caster, so it can
        check that rendered depth lies on the geometry.
        """
        x = torch.as_tensor(np.asarray(points) if not torch.is_tensor(points) else points,
                            dtype=torch.float32, device=self.device).reshape(-1, 3)
        half = torch.tensor(self.room_size / 2, dtype=torch.float32, device=self.device)
        distances = [  # to the six room planes (points are inside the room)
            x[:, 1].abs(), (x[:, 1] - 2 * half[1]).abs(),
            (x[:, 0] + half[0]).abs(), (x[:, 0] - half[0]).abs(),
            (x[:, 2] + half[2]).abs(), (x[:, 2] - half[2]).abs(),
        ]
        if len(self.box_centers):
            local = torch.einsum("bji,nbj->nbi", self.box_rotations, x[:, None] - self.box_centers)
            q = local.abs() - self.box_half
            outside = q.clamp(min=0).norm(dim=-1)
            inside = q.amax(dim=-1).clamp(max=0)
            distances.append((outside + inside).abs().amin(dim=-1))
        if len(self.sphere_centers):
            distances.append(((x[:, None] - self.sphere_centers).norm(dim=-1) - self.sphere_radii).abs().amin(-1))
        if len(self.cylinder_centers):
            radial = (x[:, None, [0, 2]] - self.cylinder_centers).norm(dim=-1) - self.cylinder_radii
            y0, y1 = self.cylinder_spans[:, 0], self.cylinder_spans[:, 1]
            vertical = torch.maximum(y0 - x[:, 1:2], x[:, 1:2] - y1)
            q = torch.stack([radial, vertical], -1)
            sdf = q.clamp(min=0).norm(dim=-1) + q.amax(dim=-1).clamp(max=0)
            distances.append(sdf.abs().amin(dim=-1))
        return torch.stack(distances, -1).amin(dim=-1)

    def description(self) -> dict:
        """The scene's parameters as JSON-ready data (for scene.json)."""
        listed = lambda t: np.round(t.cpu().numpy().astype(np.float64), 6).tolist()  # noqa: E731
        return {
            "seed": self.seed,
            **({"path": self.path_kind} if self.path_kind != "circle" else {}),
            "room_size_m": np.round(self.room_size, 6).tolist(),
            "boxes": {"centers": listed(self.box_centers), "half_sizes": listed(self.box_half)},
            "spheres": {"centers": listed(self.sphere_centers), "radii": listed(self.sphere_radii)},
            "cylinders": {"centers_xz": listed(self.cylinder_centers), "radii": listed(self.cylinder_radii),
                          "y_spans": listed(self.cylinder_spans)},
            "lights": {"positions": listed(self.light_positions), "powers": listed(self.light_powers)},
        }


class SyntheticSequence(IndexedFrameSource):
    """A synthetic scene read like a dataset (numpy frames with full GT), rendered on demand."""

    def __init__(self, scene: SyntheticScene, num_frames: int) -> None:
        self.scene = scene
        self.name = f"synthetic-seed{scene.seed}"
        self.source_indices = list(range(num_frames))

    def _load(self, index: int, source_index: int) -> Frame:
        view = self.scene.render(source_index)
        return Frame(
            index=index, source_index=source_index, timestamp=None, rgb=to_uint8(view.rgb),
            depth=view.depth.cpu().numpy(), cam_from_world=self.scene.cam_from_world(source_index)[0],
            intrinsic=self.scene.intrinsic.copy(),
        )


def invert_poses(poses: np.ndarray) -> np.ndarray:
    return np.stack([invert_pose(pose) for pose in poses])


def to_uint8(rgb: torch.Tensor) -> np.ndarray:
    return (rgb * 255.0 + 0.5).clamp(0, 255).to(torch.uint8).cpu().numpy()


@dataclass
class WrittenScene:
    """What `write_scene` produced."""

    root: Path  # the scene folder (7-Scenes "<scene>/")
    sequence_dir: Path  # root / "seq-01"
    num_frames: int
    gt_points: int
    video: Path | None


def write_scene(
    out_dir: str | Path,
    num_frames: int,
    *,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    video: bool = False,
    gt_stride: int = 8,
    fps: float = 30.0,
    device: str | torch.device = "cpu",
    on_frame: Callable[[int], None] | None = None,
    focal: float | None = None,
    path: str = "circle",
) -> WrittenScene:
    """Render `num_frames` frames and write them as a 7-Scenes scene folder.

        OUT/TestSplit.txt ("sequence1"), TrainSplit.txt (empty), scene.json, video.mp4 (if `video`)
        OUT/seq-01/frame-XXXXXX.{color.png, depth.png (uint16 mm), pose.txt (camera-to-world)}
        OUT/seq-01/intrinsics.txt, gt_cloud.ply

    The GT cloud holds the exact surface point (float32, before any depth quantisation), its normal
    and its colour, seen through every `gt_stride`-th pixel row and column of every frame; 1 keeps all
    pixels (the section-3 GT of the evaluated frames), larger strides keep long scenes small. `focal`: the
    camera's focal length in pixels (fx = fy; default 525 x width / 640, 7-Scenes' Kinect); `path`: the camera
path (PATHS).
    Everything is written under a temporary name and renamed at the end, so an interrupted run never
    leaves a folder that looks complete. Raises FileExistsError if OUT exists and is not empty.
    """
    out_dir = Path(out_dir)
    if num_frames < 1:
        raise ValueError(f"need at least one frame, got {num_frames}")
    if gt_stride < 1:
        raise ValueError(f"gt_stride must be at least 1, got {gt_stride}")
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise FileExistsError(f"{out_dir} already exists and is not empty")
    scene = SyntheticScene(seed, width=width, height=height, device=device, focal=focal, path=path)
    partial = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    shutil.rmtree(partial, ignore_errors=True)
    sequence_dir = partial / "seq-01"
    sequence_dir.mkdir(parents=True)
    writer = None
    try:
        (partial / "TestSplit.txt").write_text("sequence1\n")
        (partial / "TrainSplit.txt").write_text("")
        np.savetxt(sequence_dir / "intrinsics.txt", scene.intrinsic, fmt="%.9f")
        if video:
            writer = cv2.VideoWriter(str(partial / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
            if not writer.isOpened():
                raise OSError(f"{out_dir / 'video.mp4'}: OpenCV cannot open an mp4v video writer")
        rows, cols = slice(0, height, gt_stride), slice(0, width, gt_stride)
        per_frame = len(range(0, height, gt_stride)) * len(range(0, width, gt_stride))
        with (sequence_dir / "gt_cloud.ply").open("wb") as cloud:
            record = write_ply_header(cloud, num_frames * per_frame, normals=True, colors=True)
            for i in range(num_frames):
                view = scene.render(i)
                rgb = to_uint8(view.rgb)
                depth = view.depth.cpu().numpy()
                stem = sequence_dir / f"frame-{i:06d}"
                write_rgb(Path(f"{stem}.color.png"), rgb)
                write_depth_png(Path(f"{stem}.depth.png"), depth, 1000.0, invalid_value=65535)
                np.savetxt(Path(f"{stem}.pose.txt"), scene.world_from_camera(i)[0], fmt="%.9f")
                # Every ray of a closed room hits something, so each frame contributes per_frame points.
                cloud.write(ply_records(
                    record, view.points[rows, cols].reshape(-1, 3).cpu().numpy(),
                    view.normals[rows, cols].reshape(-1, 3).cpu().numpy(), rgb[rows, cols].reshape(-1, 3),
                ))
                if writer is not None:
                    writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                if on_frame is not None:
                    on_frame(i)
        if writer is not None:
            writer.release()
            writer = None
        metadata = {
            "generator": "ghost_pipe.datasets.synthetic", "generator_version": GENERATOR_VERSION,
            "layout": "7-Scenes", "seed": seed, "num_frames": num_frames, "width": width, "height": height, "fps": fps,
            "intrinsic": scene.intrinsic.tolist(), "depth_units": "millimetres (uint16 PNG), 65535 = invalid",
            "pose_convention": "pose.txt is camera-to-world, OpenCV camera axes; world is y-up metres",
            "scale_units": "metres", "gt_cloud": "seq-01/gt_cloud.ply", "gt_stride": gt_stride,
            "gt_points": num_frames * per_frame, "video": "video.mp4" if video else None,
            "scene": scene.description(),
        }
        (partial / "scene.json").write_text(json.dumps(metadata, indent=2) + "\n")
        if out_dir.is_dir():
            out_dir.rmdir()  # empty (checked above); rename cannot replace a directory on every platform
        os.replace(partial, out_dir)
    except BaseException:
        if writer is not None:
            writer.release()
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return WrittenScene(
        root=out_dir, sequence_dir=out_dir / "seq-01", num_frames=num_frames,
        gt_points=num_frames * per_frame, video=out_dir / "video.mp4" if video else None,
    )
