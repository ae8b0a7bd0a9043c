"""econsg's composition root: what this project hands the core (pipeline/project.py).

The core knows nothing of the project: the stage package and its order, the extra commands, which
packages' code enters the keys, which libraries change numbers, the `scene:` alias of the ingest
section and the frame dimensions all come from here. pyproject.toml names this module under the
entry-point group `pipeline.registry`.
"""

STAGES_PACKAGE = "stages"

ORDER = (
    "ingest",          # posed images, depth, labels (readers/)
    "sfm",             # SIFT + triangulation / mapping (pycolmap)
    "splat_rgb",       # 3DGS fitting of colour (Kerbl et al.)
    "depth",           # per-view depth: dataset, patch-match, or rendered from splat_rgb
    "features",        # 2D VLM per-pixel features F2D and text embeddings T
    "confidence",      # CRR step a
    "backproject",     # CRR step b
    "vote",            # CRR step c
    "prompt",          # CRR step d
    "assign",          # CRR step e
    "fuse",            # 3D contextual space M
    "autoencoder",     # low-dimensional latent space g, h
    "splat_semantic",  # 3DGS semantic field
    "render",          # latent maps, labels, relevancy of test views
    "evaluate",        # metrics.json
    "report",          # report.html
)

# Commands beyond the pipeline's own, each a module with `register(app)`.
COMMANDS = ("apps.export", "apps.query", "apps.edit", "apps.ablation", "apps.view")

# --- the composition root: what this project hands the core (pipeline/project.py) -------------
# Top-level packages whose code enters the stage keys (pipeline/ is the core: a library to them).
FIRST_PARTY = ("stages", "backends", "gaussians", "geometry", "raster", "readers", "semantic",
               "protocols", "apps")
# Third-party modules whose version changes numbers: import name -> distribution.
NUMERICS = {
    "numpy": "numpy", "torch": "torch", "zarr": "zarr", "open3d": "open3d-cpu",
    "pycolmap": "pycolmap", "cv2": "opencv-python-headless", "scipy": "scipy",
    "transformers": "transformers", "gsplat": "gsplat", "sklearn": "scikit-learn",
}
ALWAYS_LIBRARIES = ("numpy", "zarr")  # every artifact is written through them
SECTION_ALIASES = {"scene": "ingest"}
# leading dimensions stored one frame per chunk (image stacks)
FRAME_DIMS = ("view", "frame", "region", "test_view")


def resolve_device(requested: str) -> str:
    """'auto' -> 'cuda' when torch sees a GPU, else 'cpu'."""
    if requested != "auto":
        return requested
    try:
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    except ImportError:
        return "cpu"
