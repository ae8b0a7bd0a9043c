"""A small textured box room with a cube in it, ray cast analytically, for the geometry tests.

Rich multi-scale blob texture on every face so SIFT finds and matches features; exact z-depth per
pixel so tests can check triangulated points against the true surfaces.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from pipeline.stage import Outputs, memory_artifact

ROOM_LO = np.array([-2.0, -2.0, -1.2])
ROOM_HI = np.array([2.0, 2.0, 1.4])
CUBE_LO = np.array([-0.4, -0.4, -1.2])
CUBE_HI = np.array([0.4, 0.4, -0.4])
TEXELS_PER_M = 160.0


def _texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """[size, size, 3] float in 0..1: smooth noise at several scales (upsampled), per channel."""
    tex = np.zeros((size, size, 3))
    for cell, weight in ((3, 0.5), (8, 0.8), (20, 1.0)):
        coarse = rng.standard_normal((size // cell + 2, size // cell + 2, 3)).astype(np.float32)
        noise = cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
        tex += weight * noise / (noise.std() + 1e-9)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return np.clip(1.6 * (tex - 0.5) + 0.5, 0, 1)


class TexturedRoom:
    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        extent = (ROOM_HI - ROOM_LO).max()
        self.size = int(extent * TEXELS_PER_M) + 8
        # one texture per (object, axis, side): room faces 0..5, cube faces 6..11
        self.textures = [_texture(rng, self.size) for _ in range(12)]

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of points [P, 3] to the nearest surface (room walls or the cube's faces)."""
        d_room = np.minimum(points - ROOM_LO, ROOM_HI - points).min(-1)
        q = np.maximum(np.maximum(CUBE_LO - points, points - CUBE_HI), 0)
        outside = np.linalg.norm(q, axis=-1)
        inside = np.minimum(points - CUBE_LO, CUBE_HI - points).min(-1)
        d_cube = np.where(outside > 0, outside, inside)
        return np.minimum(np.abs(d_room), d_cube)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hit distance t [R] along each ray and the face id [R]."""
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
            t0 = (ROOM_LO - origins) * inv
            t1 = (ROOM_HI - origins) * inv
            t_exit_axes = np.maximum(t0, t1)
            axis = t_exit_axes.argmin(-1)
            t_room = t_exit_axes.min(-1)
            side = (dirs[np.arange(len(dirs)), axis] > 0).astype(int)
            face = axis * 2 + side
            c0 = (CUBE_LO - origins) * inv
            c1 = (CUBE_HI - origins) * inv
            near_axes = np.minimum(c0, c1)
            t_near = near_axes.max(-1)
            t_far = np.maximum(c0, c1).min(-1)
            hit_cube = (t_near <= t_far) & (t_near > 1e-6) & (t_near < t_room)
            cube_axis = near_axes.argmax(-1)
            cube_side = (dirs[np.arange(len(dirs)), cube_axis] < 0).astype(int)
        t = np.where(hit_cube, t_near, t_room)
        face = np.where(hit_cube, 6 + cube_axis * 2 + cube_side, face)
        return t, face

    def shade(self, points: np.ndarray, face: np.ndarray) -> np.ndarray:
        rgb = np.zeros((len(points), 3))
        for f in range(12):
            sel = face == f
            if not sel.any():
                continue
            axis = (f % 6) // 2
            a, b = [i for i in range(3) if i != axis]
            ua = (points[sel, a] - ROOM_LO[a]) * TEXELS_PER_M + 2
            ub = (points[sel, b] - ROOM_LO[b]) * TEXELS_PER_M + 2
            for c in range(3):
                rgb[sel, c] = ndimage.map_coordinates(self.textures[f][..., c], [ua, ub], order=1, mode="reflect")
        return rgb

    def render(self, K: np.ndarray, c2w: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """uint8 image [H, W, 3] and z-depth [H, W] of one OpenCV camera."""
        v, u = np.mgrid[0:height, 0:width].astype(np.float64)
        d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        dirs = d_cam @ c2w[:3, :3].T
        origins = np.broadcast_to(c2w[:3, 3], dirs.shape)
        t, face = self.cast(origins, dirs)
        points = origins + t[:, None] * dirs
        rgb = self.shade(points, face)
        depth = t  # d_cam has unit z, so the ray parameter is the z-depth
        image = np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8).reshape(height, width, 3)
        return image, depth.reshape(height, width).astype(np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV c2w of a camera at `eye` looking at `target` (z forward, y down)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], 1)
    c2w[:3, 3] = eye
    return c2w


def arc_cameras(num_views: int, radius: float = 1.5, span_deg: float = 150.0, height: float = 0.2) -> np.ndarray:
    """c2w [N, 4, 4] on an arc around the cube, all looking at its top."""
    angles = np.deg2rad(np.linspace(-span_deg / 2, span_deg / 2, num_views)) - np.pi / 2
    poses = []
    for i, a in enumerate(angles):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height + 0.1 * np.sin(3 * i)])
        poses.append(look_at(eye, np.array([0.0, 0.0, -0.6])))
    return np.stack(poses)


def ingest_artifact(num_views: int = 8, width: int = 200, height: int = 150, test_every: int = 0,
                    seed: int = 0, with_depth: bool = True):
    """An in-memory `ingest` artifact of the room (schema of docs/stages.md)."""
    room = TexturedRoom(seed)
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    c2w = arc_cameras(num_views)
    images, depths = zip(*(room.render(K, p, width, height) for p in c2w))
    views = np.arange(num_views)
    test = views[test_every - 1::test_every] if test_every else views[:0]
    train = np.setdiff1d(views, test)
    out = Outputs()
    out.add("images", np.stack(images), ("view", "y", "x", "rgb"))
    out.add("K", np.repeat(K[None], num_views, 0), ("view", "r", "c"))
    out.add("c2w", c2w, ("view", "r", "c"))
    depth = np.stack(depths) if with_depth else np.full((num_views, height, width), np.nan, np.float32)
    out.add("depth", depth, ("view", "y", "x"))
    out.add("labels", np.full((num_views, height, width), -1, np.int16), ("view", "y", "x"))
    out.add("class_names", np.array([], dtype=str), ("class",))
    out.add("train", train.astype(np.int64), ("train_view",))
    out.add("test", test.astype(np.int64), ("test_view",))
    out.attrs.update(format="textured_room", has_depth=with_depth, has_labels=False, width=width,
                     height=height, num_views=num_views, background=None)
    return memory_artifact("ingest", out), room
