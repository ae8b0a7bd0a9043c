"""outputs/bench.json after a partial `python -m bench MODULE`: the module's figures of the last
run are replaced whole (none of another seed list survives), the others' kept."""

from bench.__main__ import merge


def test_a_module_that_ran_replaces_all_its_figures_and_keeps_the_others():
    previous = {"edit_seed0_sofa_hole_after_db": 19.0, "edit_seed1_sofa_hole_after_db": 20.0,
                "edit_hole_psnr_db": 19.5, "raster_fwd_bwd_ms": 17.0, "legacy": 1.0}
    owner = {"edit_seed0_sofa_hole_after_db": "edit", "edit_seed1_sofa_hole_after_db": "edit",
             "edit_hole_psnr_db": "edit", "raster_fwd_bwd_ms": "raster"}
    rows = [("edit", "edit_seed3_sofa_hole_after_db", 21.0, "dB"), ("edit", "edit_hole_psnr_db", 21.0, "dB")]
    figures, owners = merge(previous, owner, rows, {"edit"})
    assert figures == {"edit_seed3_sofa_hole_after_db": 21.0, "edit_hole_psnr_db": 21.0,
                       "raster_fwd_bwd_ms": 17.0, "legacy": 1.0}
    assert owners == {"edit_seed3_sofa_hole_after_db": "edit", "edit_hole_psnr_db": "edit",
                      "raster_fwd_bwd_ms": "raster"}


def test_a_module_that_failed_keeps_its_old_figures():
    previous, owner = {"raster_fwd_bwd_ms": 17.0}, {"raster_fwd_bwd_ms": "raster"}
    figures, owners = merge(previous, owner, [], set())
    assert figures == previous and owners == owner
