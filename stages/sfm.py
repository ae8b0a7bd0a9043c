"""Structure from motion: SIFT features, matching, and sparse 3D points with their tracks.

The sparse point cloud initialises the RGB Gaussians (3DGS, Kerbl et al.) and is the set of points
the 3D contextual space M lives on (paper §4.3). COLMAP (pycolmap) does the work on the training
views only:

1. SIFT on every training view;
2. matching, exhaustive for small captures, sequential for video-like ones, with two-view
   geometric verification;
3. with the ingested poses: triangulation against those fixed cameras; without them (or when
   `use_known_poses` is off): incremental mapping, then a similarity fitted on the camera centres
   brings the result back into the ingested world frame;
4. points with short tracks or large reprojection error are dropped; too few registered views or
   points stop the stage.

COLMAP reads images from files, so they are written to a private temporary directory for the
duration of `run`; nothing else touches the disk. COLMAP's pixel centres sit at +0.5 from ours;
every coordinate is converted at that boundary.
"""

from __future__ import annotations

import contextlib
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from geometry.alignment import apply_similarity, fit_similarity_from_poses, transform_c2w
from geometry.cameras import COLMAP_PIXEL_OFFSET, c2w_from_colmap, colmap_from_c2w, colmap_pinhole_params
from pipeline.stage import Context, Inputs, Outputs, StageError
from pipeline.config import between, positive, non_negative, unit, one_of

VERSION = 1
INPUTS = ("ingest",)

MATCHERS = ("auto", "exhaustive", "sequential")


@dataclass(frozen=True)
class Params:
    matcher: str = "auto"
    """Image pairs to match: 'exhaustive' (every pair), 'sequential' (each view with the next
    `sequential_overlap` in capture order), or 'auto' (exhaustive up to `exhaustive_max_views`
    training views, sequential beyond)."""
    exhaustive_max_views: int = 150
    """Largest number of training views 'auto' still matches exhaustively."""
    sequential_overlap: int = 10
    """Sequential matching: how many following views each view is matched with (COLMAP default)."""
    max_image_size: int = 1600
    """Longest image side SIFT sees, in pixels; larger views are downscaled for extraction only
    (keypoints come back in full-resolution coordinates)."""
    max_num_features: int = 8192
    """SIFT keypoints kept per view (COLMAP default)."""
    peak_threshold: float = 0.02 / 3
    """SIFT contrast threshold (COLMAP default 0.02 / octave_resolution); lower finds more
    keypoints on low-contrast or small images."""
    first_octave: int = -1
    """SIFT first octave; -1 upsamples the image once, which helps small images (COLMAP default)."""
    max_ratio: float = 0.8
    """Lowe ratio test for descriptor matches (COLMAP default)."""
    min_num_inliers: int = 15
    """Two-view geometric verification: fewest inlier matches for a pair to count (COLMAP default)."""
    use_known_poses: bool = True
    """Triangulate with the ingested poses fixed (True), or recover poses by incremental mapping
    and align them back to the ingested frame (False). Without ingested poses, mapping is used."""
    mapper_min_pose_inliers: int = 15
    """Incremental mapping: fewest 2D-3D inliers to register a view (COLMAP's 30 leaves views of
    small images, e.g. the 160x120 demo, unregistered)."""
    min_track_length: int = 2
    """Fewest views a kept point is observed in."""
    max_reprojection_error: float = 4.0
    """Largest mean reprojection error, in pixels, of a kept point (COLMAP's filter default)."""
    min_triangulation_angle: float = 1.5
    """Smallest triangulation angle of a kept point, in degrees (COLMAP default)."""
    min_view_points: int = 10
    """A view counts as registered when it observes at least this many kept points."""
    min_registered_fraction: float = 0.8
    """Stop with an error when fewer than this fraction of the training views register."""
    min_points: int = 100
    """Stop with an error when fewer points than this survive the filters."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapper, for repeatable runs."""
    deterministic: bool = True
    """Bit-identical points run to run: SIFT extraction, matching and triangulation / mapping
    (bundle adjustment) on one thread. Threaded extraction stores the views in the order its
    threads finish, so image ids, and with them the points, vary (demo: 2411 to 2414 points);
    threaded matching was kept until session 9, when one CI run of the determinism test got 381
    points on two threads against 385 on one (not traced; likely the order in which the threads
    write the verified pairs to the database). Off: every step on `threads` threads."""


@contextlib.contextmanager
def _quiet_colmap(level: int = 2) -> Iterator[None]:
    """COLMAP logs every image at INFO; keep the runner's progress readable."""
    import pycolmap

    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _image_name(view: int) -> str:
    return f"{view:06d}.png"


def _view_of(name: str) -> int:
    return int(Path(name).stem)


def check_params(params: Params) -> None:
    if params.matcher not in MATCHERS:
        raise StageError(f"sfm.matcher: expected one of {MATCHERS}, got {params.matcher!r}")
    if params.min_track_length < 2:
        raise StageError(f"sfm.min_track_length: a point needs at least 2 views, got {params.min_track_length}")
    if not 0.0 <= params.min_registered_fraction <= 1.0:
        raise StageError(f"sfm.min_registered_fraction: expected a fraction in [0, 1], got {params.min_registered_fraction}")


def _read_ingest(ingest) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """(train views, K [V, 3, 3], c2w [V, 4, 4], has_poses) with the schema checked."""
    for name in ("images", "K", "c2w", "train"):
        if name not in ingest:
            raise StageError(f"ingest.{name}: missing array; sfm needs images, K, c2w and train")
    train = np.asarray(ingest.np("train"), dtype=np.int64)
    K = np.asarray(ingest.np("K"), dtype=np.float64)
    c2w = np.asarray(ingest.np("c2w"), dtype=np.float64)
    num_views = ingest["images"].shape[0]
    if len(train) < 2:
        raise StageError(f"ingest.train: sfm needs at least 2 training views, got {len(train)}")
    if train.min() < 0 or train.max() >= num_views:
        raise StageError(f"ingest.train: view indices must lie in 0..{num_views - 1}, got {train.min()}..{train.max()}")
    if K.shape != (num_views, 3, 3) or c2w.shape != (num_views, 4, 4):
        raise StageError(f"ingest.K / ingest.c2w: expected ({num_views}, 3, 3) and ({num_views}, 4, 4), got {K.shape} and {c2w.shape}")
    if not np.isfinite(K[train]).all():
        raise StageError("ingest.K: sfm needs finite intrinsics for every training view")
    if np.abs(K[train, 0, 1]).max() > 1e-9:
        raise StageError("ingest.K: sfm uses COLMAP's PINHOLE model, which has no skew; K[0, 1] must be 0")
    has_poses = bool(ingest.attrs.get("has_poses", True)) and bool(np.isfinite(c2w[train]).all())
    return train, K, c2w, has_poses


def _write_images(ingest, train: np.ndarray, image_dir: Path, ctx: Context) -> None:
    import cv2

    images = ingest["images"]
    for view in ctx.progress(train.tolist(), total=len(train), desc="sfm: write views", unit="view"):
        rgb = np.asarray(images[view])
        if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
            raise StageError(f"ingest.images[{view}]: expected (y, x, 3) uint8, got {rgb.shape} {rgb.dtype}")
        cv2.imwrite(str(image_dir / _image_name(view)), np.ascontiguousarray(rgb[..., ::-1]))


def _extract(params: Params, db_path: Path, image_dir: Path, train: np.ndarray, K: np.ndarray,
             device, num_threads: int) -> None:
    import pycolmap

    shared = bool(np.allclose(K[train], K[train[0]]))
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(repr(float(p)) for p in colmap_pinhole_params(K[train[0]]))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = params.max_image_size
    extraction.num_threads = num_threads
    extraction.sift.max_num_features = params.max_num_features
    extraction.sift.peak_threshold = params.peak_threshold
    extraction.sift.first_octave = params.first_octave
    pycolmap.extract_features(
        db_path, image_dir, image_names=[_image_name(v) for v in train.tolist()],
        camera_mode=pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE,
        reader_options=reader, extraction_options=extraction, device=device)
    if not shared:
        db = pycolmap.Database.open(str(db_path))
        try:
            cameras = {c.camera_id: c for c in db.read_all_cameras()}
            for image in db.read_all_images():
                camera = cameras[image.camera_id]
                camera.params = colmap_pinhole_params(K[_view_of(image.name)])
                db.update_camera(camera)
        finally:
            db.close()


def _match(params: Params, db_path: Path, num_train: int, device, num_threads: int) -> str:
    import pycolmap

    matcher = params.matcher
    if matcher == "auto":
        matcher = "exhaustive" if num_train <= params.exhaustive_max_views else "sequential"
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.sift.max_ratio = params.max_ratio
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = params.min_num_inliers
    verification.ransac.random_seed = params.seed
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(db_path, matching_options=matching, verification_options=verification, device=device)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = params.sequential_overlap
        pycolmap.match_sequential(db_path, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=device)
    return matcher


def _pipeline_options(params: Params, num_threads: int):
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = num_threads
    options.random_seed = params.seed
    options.min_num_matches = params.min_num_inliers
    options.multiple_models = True
    options.min_model_size = 3
    # The ingested intrinsics are trusted; only poses and points are estimated.
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    options.mapper.abs_pose_min_num_inliers = params.mapper_min_pose_inliers
    options.mapper.filter_max_reproj_error = params.max_reprojection_error
    options.mapper.filter_min_tri_angle = params.min_triangulation_angle
    options.triangulation.min_angle = params.min_triangulation_angle
    options.triangulation.ignore_two_view_tracks = params.min_track_length > 2
    options.triangulation.merge_max_reproj_error = params.max_reprojection_error
    options.triangulation.complete_max_reproj_error = params.max_reprojection_error
    return options


def _triangulate_known(params: Params, db_path: Path, image_dir: Path, work: Path, c2w: np.ndarray,
                       num_threads: int):
    """Points triangulated against the ingested (fixed) cameras."""
    import pycolmap

    reconstruction = pycolmap.Reconstruction()
    db = pycolmap.Database.open(str(db_path))
    try:
        for camera in db.read_all_cameras():
            reconstruction.add_camera(camera)
        for rig in db.read_all_rigs():
            reconstruction.add_rig(rig)
        images = {image.frame_id: image for image in db.read_all_images()}
        for frame in db.read_all_frames():
            R_cw, t_cw = colmap_from_c2w(c2w[_view_of(images[frame.frame_id].name)])
            frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R_cw), t_cw)
            reconstruction.add_frame(frame)
        for image in images.values():
            reconstruction.add_image(image)
    finally:
        db.close()
    out_dir = work / "triangulated"
    out_dir.mkdir()
    return pycolmap.triangulate_points(reconstruction, db_path, image_dir, out_dir, clear_points=True,
                                       options=_pipeline_options(params, num_threads), refine_intrinsics=False)


def _map_incremental(params: Params, db_path: Path, image_dir: Path, work: Path, num_threads: int,
                     train: np.ndarray):
    """The largest model incremental mapping finds, in COLMAP's own world frame."""
    import pycolmap

    out_dir = work / "mapped"
    out_dir.mkdir()
    models = pycolmap.incremental_mapping(db_path, image_dir, out_dir, options=_pipeline_options(params, num_threads))
    if not models:
        raise StageError(
            f"sfm: incremental mapping registered none of the {len(train)} training views "
            f"{train.tolist()} (too few verified matches; try sfm.use_known_poses, sfm.peak_threshold "
            f"or sfm.max_image_size)")
    return max(models.values(), key=lambda r: r.num_reg_images())


def _registered_c2w(reconstruction) -> dict[int, np.ndarray]:
    """Full-index view -> c2w of every image the reconstruction has a pose for."""
    poses = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            cam_from_world = image.cam_from_world()
            poses[_view_of(image.name)] = c2w_from_colmap(cam_from_world.rotation.matrix(), cam_from_world.translation)
    return poses


def _collect_points(reconstruction, params: Params) -> dict[str, np.ndarray]:
    """Points, colours, errors and CSR tracks (full view index, our pixel convention), filtered."""
    reconstruction.update_point_3d_errors()
    view_of_image = {image_id: _view_of(image.name) for image_id, image in reconstruction.images.items()}
    xyz, colors, errors, ptr, track_view, track_xy = [], [], [], [0], [], []
    for point_id in sorted(reconstruction.point3D_ids()):
        point = reconstruction.points3D[point_id]
        elements = point.track.elements
        if len(elements) < params.min_track_length or not point.error <= params.max_reprojection_error:
            continue
        obs = sorted(((view_of_image[e.image_id], reconstruction.images[e.image_id].points2D[e.point2D_idx].xy)
                     for e in elements), key=lambda o: o[0])
        xyz.append(point.xyz)
        colors.append(point.color)
        errors.append(point.error)
        for view, xy in obs:
            track_view.append(view)
            track_xy.append(np.asarray(xy) - COLMAP_PIXEL_OFFSET)
        ptr.append(len(track_view))
    return {
        "points": np.asarray(xyz, dtype=np.float64).reshape(-1, 3),
        "colors": np.asarray(colors, dtype=np.uint8).reshape(-1, 3),
        "errors": np.asarray(errors, dtype=np.float32),
        "track_ptr": np.asarray(ptr, dtype=np.int64),
        "track_view": np.asarray(track_view, dtype=np.int32),
        "track_xy": np.asarray(track_xy, dtype=np.float32).reshape(-1, 2),
    }


def run(params: Params, inputs: Inputs, ctx: Context) -> Outputs:
    import pycolmap

    check_params(params)
    ingest = inputs["ingest"]
    train, K, c2w, has_poses = _read_ingest(ingest)
    known = params.use_known_poses and has_poses
    device = pycolmap.Device.auto if (ctx.device.startswith("cuda") and pycolmap.has_cuda) else pycolmap.Device.cpu
    num_threads = int(ctx.threads) if ctx.threads else -1
    pycolmap.set_random_seed(params.seed)
    ordered_threads = 1 if params.deterministic else num_threads

    steps = ["write views", "extract SIFT", "match", "triangulate" if known else "map"]
    with tempfile.TemporaryDirectory(prefix="econsg-sfm-") as tmp, _quiet_colmap():
        work = Path(tmp)
        image_dir = work / "images"
        image_dir.mkdir()
        db_path = work / "database.db"
        for step in ctx.progress(steps, total=len(steps), desc="sfm", unit="step"):
            if step == "write views":
                _write_images(ingest, train, image_dir, ctx)
            elif step == "extract SIFT":
                _extract(params, db_path, image_dir, train, K, device, ordered_threads)
            elif step == "match":
                matcher = _match(params, db_path, len(train), device, ordered_threads)
                ctx.log(f"sfm: {matcher} matching of {len(train)} views")
            elif known:
                reconstruction = _triangulate_known(params, db_path, image_dir, work, c2w, ordered_threads)
            else:
                reconstruction = _map_incremental(params, db_path, image_dir, work, ordered_threads, train)
        track = _collect_points(reconstruction, params)
        mapped_c2w = {} if known else _registered_c2w(reconstruction)

    attrs: dict = {"poses": "known" if known else "mapped", "matcher": matcher, "frame": "ingest",
                   # GPU SIFT and matching are not bit-reproducible
                   "reproducible": bool(params.deterministic and device == pycolmap.Device.cpu)}
    if not known:
        if has_poses and len(mapped_c2w) >= 2:
            views = sorted(mapped_c2w)
            src = np.stack([mapped_c2w[v] for v in views])
            sim = fit_similarity_from_poses(src, c2w[views])
            track["points"] = apply_similarity(sim, track["points"])
            aligned = transform_c2w(sim, src)
            centre_error = np.linalg.norm(aligned[:, :3, 3] - c2w[views, :3, 3], axis=-1)
            attrs["alignment_scale"] = float(sim.scale)
            attrs["alignment_centre_rmse"] = float(np.sqrt((centre_error ** 2).mean()))
        else:
            # Nothing to align to: the points stay in COLMAP's arbitrary frame.
            attrs["frame"] = "colmap"

    observations = np.bincount(track["track_view"], minlength=len(c2w))
    registered = [v for v in train.tolist() if observations[v] >= params.min_view_points
                  and (known or v in mapped_c2w)]
    unregistered = sorted(set(train.tolist()) - set(registered))
    num_points = len(track["points"])
    if len(registered) < params.min_registered_fraction * len(train):
        raise StageError(
            f"sfm.min_registered_fraction: {len(registered)} of {len(train)} training views registered "
            f"(each needs >= {params.min_view_points} points), below {params.min_registered_fraction:.2f}; "
            f"unregistered views: {unregistered}")
    if num_points < params.min_points:
        raise StageError(
            f"sfm.min_points: {num_points} points survived (track >= {params.min_track_length} views, "
            f"error <= {params.max_reprojection_error} px), expected at least {params.min_points}; "
            f"points per training view: {dict(zip(train.tolist(), observations[train].tolist()))}")

    out = Outputs()
    out.add("points", track["points"].astype(np.float32), ("point", "xyz"))
    out.add("colors", track["colors"], ("point", "rgb"))
    out.add("errors", track["errors"], ("point",))
    out.add("track_ptr", track["track_ptr"], ("point+1",))
    out.add("track_view", track["track_view"], ("obs",))
    out.add("track_xy", track["track_xy"], ("obs", "xy"))
    track_lengths = np.diff(track["track_ptr"])
    out.attrs.update(
        attrs,
        registered_views=len(registered),
        num_train_views=len(train),
        unregistered_views=unregistered,
        num_points=num_points,
        mean_track_length=float(track_lengths.mean()) if num_points else 0.0,
        mean_reprojection_error=float(track["errors"].mean()) if num_points else 0.0,
        observations_per_view=observations.tolist(),
    )
    return out


# Checked when the config loads (pipeline/config.py), before any stage runs.
RANGES = {
    "matcher": one_of(*MATCHERS), "exhaustive_max_views": between(2),
    "sequential_overlap": between(1), "max_image_size": between(16), "max_num_features": between(16),
    "peak_threshold": positive(), "max_ratio": between(0, 1, lo_open=True), "min_num_inliers": between(1),
    "mapper_min_pose_inliers": between(1), "min_track_length": between(2),
    "max_reprojection_error": positive(), "min_triangulation_angle": non_negative(),
    "min_view_points": non_negative(), "min_registered_fraction": unit(), "min_points": non_negative(),
}
