"""Camera geometry shared by stages: projection, back-projection, visibility, frame conversions.

Conventions (docs/stages.md): OpenCV cameras (x right, y down, z forward), `c2w` camera-to-world
4x4, `K` in pixels with the centre of pixel (row v, column u) at image coordinates (u, v) exactly.
Depth is z-depth along the camera's optical axis, not distance along the ray.

`geometry.cameras` is the public surface; `geometry.alignment` holds the similarity fit used to
bring an SfM reconstruction back into the ingested frame.
"""

from geometry.alignment import Similarity, apply_similarity, fit_similarity, fit_similarity_from_poses, transform_c2w
from geometry.cameras import (
    backproject,
    c2w_from_colmap,
    camera_centers,
    colmap_from_c2w,
    colmap_pinhole_params,
    k_from_colmap_pinhole,
    opencv_from_opengl,
    pixel_grid,
    project,
    visible,
    world_to_camera,
)

__all__ = [
    "Similarity", "apply_similarity", "fit_similarity", "fit_similarity_from_poses", "transform_c2w",
    "backproject", "c2w_from_colmap", "camera_centers", "colmap_from_c2w", "colmap_pinhole_params",
    "k_from_colmap_pinhole", "opencv_from_opengl", "pixel_grid", "project", "visible",
    "world_to_camera",
]
