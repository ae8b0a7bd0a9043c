"""The method's steps, one module each, in the order the data flows (paper §4).

`ORDER` is the registry the runner reads: a stage whose module does not exist yet is left out of
the graph together with everything downstream of it.
"""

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
