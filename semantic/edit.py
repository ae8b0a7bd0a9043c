"""Object removal that leaves the room: a complete selection, then the revealed hole filled.

Selection (`select_object`), three rules, each counted:
1. latent: Gaussians whose own latent is relevant to the text (`semantic.query.select_gaussians`);
2. footprint: Gaussians whose blending weight over the training views falls mostly inside the
   object's 2D masks (a vote by blending weight, `semantic.field.blend_votes`, as the consensus
   labels are voted), the masks being the rendered field's relevancy or the CRR labels;
3. cluster: Gaussians never seen in any training view (no blending weight anywhere) whose centre
   lies in a cell of the object's 3D cluster (the inside of the object: no view can vote for it).
Only the largest 26-connected cluster of rules 1-2 is kept (strays elsewhere are dropped), its
cells joined through the Gaussians the field labels the object's class that no rule selected
(`cluster_bridges`, off by default: a bed's foot beyond its too faint side); a part so joined that
lies on a surface plane the fill finds stays (`bridges_off_surfaces`: the floor under a table).

Filling (`fill_removed`): the training views are rendered without the object; the pixels of the
object's footprint that the remaining Gaussians do not cover (or cover only with Gaussians no
training view ever saw, which are dropped, or with what is left in the object's cells off the
surface planes and labelled the object or a surface: its residue, dropped too, with what continues
it in place and colour just outside those cells and is no other object, `residue_colour`, default;
but not what is joined to another object, such as a chair's legs at a table, `residue_keep_others`,
default; or mostly with
what else is left in the object's cells, pressed against a surface; with `repaint_surface`,
default, also those on a surface plane that they do cover, where a few large Gaussians of the wall
or the floor that reached behind the object draw a smear; but not those drawn off the surfaces by
another object behind it, `keep_others`, default: a sizeable group of Gaussians the field labels
another class that reaches out of the object's box, `other_objects`) are inpainted in
2D (colour and depth, OpenCV's Telea, each surface from its own pixels outside the footprint; or,
with `plane_texture`, from one texture per plane in the plane's coordinates); with `plane_offsets`
(default) a hole pixel on a surface plane whose spot some training view saw takes that colour (the
views' pixels of the plane back-projected into its 2D coordinates, each at its exact spot, weighted
by their distance to the texel: `sharp_texture`), one no view saw
keeps the per-view inpainting plus the texture's fine detail copied along its dominant offsets
(the peaks of its masked autocorrelation: a wallpaper's period, the planks' direction), or, where
the plane's texture repeats on a 2D lattice (`lattice`, default), times the motif folded from
every seen sample at its phase (the hidden wallpaper in phase with the visible); with `stripes`
(default) a hole texel no view saw on a plane whose texture is made of stripes also takes its
stripe's tone (the planks of a floor, each its own tone along its length: `plane_stripes`, the rows
of the seen texture across the stripes, checked on held-out samples); a hole pixel lies
only on a plane behind the object there (`behind_planes`, default); with `light_shadow` (default)
the object's shadow is lifted where one point light, its position estimated from the planes'
brightness around the object (Lambert shading and a hard shadow of the object's occupancy), casts
it, except where another thing near it shadows the same spot (`light_others`, default; that shadow
counted in the light's search too, `light_search_others`, default); with
`deshadow` (off by default: on validation it costs the bed's outside 0.14 dB) the object's shadow
is first lifted off the planes (with `shadow_from_data`, default when `deshadow` is on: on each plane the object lies on one side of, the dark connected parts that meet what the
object covers along the plane's normal, brightened to the plane's brightness around them; no light
is read), in
the kept Gaussians and in the training views the fill is fitted to; new Gaussians are
seeded on the surface planes with the inpainted colour; then the new
Gaussians and the remaining ones that lie mostly inside the hole are fine-tuned on those views
with the 3DGS loop of `gaussians.train.fit` (colour and geometry, no density control), every
other Gaussian frozen (its gradient zeroed, so Adam never moves it).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from semantic.field import blend_votes
from semantic.rendering import Camera, Geometry, render_channels, view_colors


@dataclass(frozen=True)
class EditOptions:
    """Everything an edit's result depends on besides the scene and the text (its cache params)."""

    threshold: float = 0.5
    """Relevancy above which a Gaussian's own latent (rule 1) or a pixel of the field (masks) matches."""
    min_opacity: float = 0.1
    """Rule 1 ignores Gaussians more transparent than this."""
    negatives: str = "vocabulary"
    """'vocabulary' or 'canonical' negatives of the relevancy (as for `econsg query`)."""
    masks: str = "field"
    """The object's 2D masks in the training views: 'field' (the rendered field's relevancy above
    `threshold`) or 'crr' (the CRR labels of `assign` equal to the vocabulary class nearest the text)."""
    footprint: bool = True
    """Rule 2: add Gaussians whose blending weight falls mostly inside the masks."""
    inside_fraction: float = 0.5
    """Rule 2: the fraction of a Gaussian's training blending weight that must fall inside the masks."""
    cluster: bool = True
    """Rule 3 (unseen Gaussians in the object's cells) and the largest-cluster filter."""
    cell_fraction: float = 0.03
    """Cell of the 3D cluster grid, as a fraction of the scene's extent."""
    min_seen_weight: float = 0.05
    """A Gaussian whose blending weight summed over all training pixels is below this was never seen."""
    cluster_bridges: bool = False
    """The largest-cluster filter joins the selected Gaussians through the Gaussians the field
    labels the object's class (its argmax over the vocabulary) that no rule selected: a part of the
    object beyond a gap of such Gaussians (a bed's foot, its side between too faint for rules 1-2)
    is kept, not dropped as a stray. The bridges themselves are not selected."""
    bridges_off_surfaces: bool = False
    """With `cluster_bridges`, a part kept only through the bridges goes with the object only off
    the surface planes the fill finds (beyond `residue_off` plane tolerances of each): the floor
    under a table or the wall at a bed's foot that the field called the object stays."""
    bridge_reach: int = 0
    """With `cluster_bridges`, only the bridges within this many cells of the largest cluster of
    rules 1-2 join (0: any; the floor the field calls 'table' can chain a table to the far wall)."""
    fill: bool = True
    """Remove only (False, as before), or inpaint the revealed hole and fine-tune (True)."""
    iterations: int = 300
    """Fine-tune steps (one training view each)."""
    hole_alpha: float = 0.5
    """A pixel belongs to the object's footprint where the removed Gaussians' opacity there exceeds this."""
    cover_alpha: float = 0.8
    """A footprint pixel is kept as rendered (not inpainted) where the remaining Gaussians cover it this much."""
    dilate_px: int = 2
    """The footprint is grown by this many pixels (the object's anti-aliased edge)."""
    inpaint_radius: float = 5.0
    """OpenCV inpainting radius in pixels."""
    max_new: int = 4000
    """New Gaussians seeded in the hole, at most (spread over the training views)."""
    new_opacity: float = 0.7
    """Opacity of the seeded Gaussians."""
    max_fraction: float = 0.5
    """A selection of more than this fraction of the Gaussians is refused."""
    vote_downsample: int = 2
    """The blending-weight votes (footprint rule, refitted Gaussians) are taken at 1/this resolution."""
    plane_texture: bool = False
    """Colour a hole pixel on a surface plane from that plane's one texture (its seen Gaussians in
    the plane's 2D coordinates, the hole inpainted there), the same in every view; False: inpaint
    each view in 2D (Telea, per surface)."""
    texture_cell: float = 0.004
    """Texel of the plane textures, as a fraction of the scene's extent."""
    keep_others: bool = True
    """A footprint pixel drawn off the surface planes (blending weight >= `others_weight`) by kept
    Gaussians that the field labels another object (neither the text's class nor a surface's) is
    kept as rendered: something else stood there (a chair behind the table); False: every
    off-surface footprint pixel is inpainted as the surface behind it. Such Gaussians count as
    another object only in a sizeable group that reaches out of the object's box (`others_min_size`,
    `others_outside`, `other_objects`): without those two (session 5) it kept a table's legs, a few
    of whose Gaussians the field calls chair, and lost. On since session 15 by the rule on
    configs/val.yaml's three fits, held on both val-fixed sets (README "Object removal")."""
    repaint_surface: bool = True
    """A footprint pixel on a surface plane that the remaining Gaussians cover is recoloured from
    the plane's texture like the hole (what the views saw of the plane there, its shading, the
    stripes' tone, the motif), not kept as they render it: the few large Gaussians of a wall or a
    floor that reached behind the object draw a smear there (on val.yaml fit 0 the pixels of the
    sofa kept that way were 6 % of its training views' pixels and 25 % of their fill error).
    A pixel `keep_others` keeps is kept still. False: kept as rendered where they cover it
    (`cover_alpha`). On since session 15 by the rule (README "Object removal")."""
    others_min_size: float = 0.005
    """With `keep_others`: a group of such Gaussians (26-connected cells of `light_cell`) counts as
    another object only with at least this fraction of the object's selected Gaussians; a smaller
    group (a few of the object's own Gaussians the field labels another class: a table leg's called
    chair) is repainted with the rest. 0: every such Gaussian counts. 0.005 from val.yaml fit 0's
    table (0.003 / 0.005 / 0.01: its fill targets 19.50 / 20.05 / 20.05 dB)."""
    others_outside: float = 0.5
    """With `keep_others`: such a group counts as another object only where at least this fraction
    of it lies outside the object's box (the 2nd to 98th percentiles of its selected Gaussians):
    what is left of the object itself, labelled another class, lies inside it (a red sofa's residue
    labelled bed in val-fixed room 100). 0: wherever it lies."""
    others_weight: float = 0.1
    """With `keep_others`: a footprint pixel is kept as rendered, not repainted from its surface's
    texture, where the other objects' Gaussians make at least this fraction of its rendered weight
    (lower: more of a chair's edges and legs behind the table are kept, and more of the floor
    they blur). 0.5 until session 16; 0.1 by val.yaml fit 0's table (README "Object removal")."""
    deshadow: bool = False
    """Lift the object's shadow off the surfaces it stood on and against: on each plane, the region
    the object covers along the plane's normal (its shadow under a light in front of the plane, an
    assumption: no light is known) is brightened by the ratio of the plane's median brightness
    around it to inside it (measured on the seen Gaussians on the plane), in the kept Gaussians'
    colour and in the training views the fill is fitted to; only where the inside is darker."""
    deshadow_split: bool = True
    """With `deshadow`: only what in the region is darker than the ring's 10th percentile is taken
    as shadow and brightened (False: the whole region)."""
    shadow_from_data: bool = True
    """With `deshadow`: the shadow is what the plane's kept Gaussians show darker than
    `shadow_ratio` of the ring's median (smoothed over a cell), in the connected dark regions that
    meet the object's grown cover, within the ring's outer edge (a point light's shadow falls beside
    the cover too); those Gaussians below the ring's median are brightened by the ring's median over
    theirs (replaces the grown cover and `deshadow_split`). Only on the planes the object stands
    on one side of (the floor under it, the wall behind it)."""
    shadow_ratio: float = 0.8
    """With `shadow_from_data`: a cell is dark below this fraction of the ring's median brightness."""
    deshadow_margin: float = 0.03
    """The shadow region is the object's cover grown by this fraction of the scene's extent."""
    plane_offsets: bool = True
    """Colour a hole pixel on a surface plane from that plane's texture assembled from the training
    views (each seen pixel back-projected into the plane's 2D coordinates), its unseen texels filled
    by copying along the texture's dominant offsets (the peaks of its masked autocorrelation: a
    wallpaper's period, a plank's direction), the same colour in every view; False: the per-view
    inpainting alone."""
    offset_detail: float = 3.0
    """> 0: a texel no view saw gets only the texture's detail finer than this many texels (its
    difference from a blur of this sigma) copied along the offsets, added to the per-view
    inpainting (which keeps the shading across the hole); a texel some view saw gets that colour;
    0: the copies replace the per-view colour."""
    offset_count: int = 8
    """How many dominant offsets a plane texture is filled along (their copies averaged); 0: only
    the texels some training view saw recolour the hole."""
    sharp_texture: bool = True
    """With `plane_offsets`: a texel of the plane texture is the Gaussian-weighted mean (sigma
    `sharp_sigma` texels) of the views' samples around its centre, each at its exact spot on the
    plane (a pixel's ray meets the plane there); False: each sample rounded to its nearest texel,
    the texels averaged and blurred by 0.8 texel (which halves the wallpaper's fine contrast)."""
    sharp_sigma: float = 0.25
    """With `sharp_texture`: the weight's sigma in texels (samples within one texel count)."""
    lattice: bool = True
    """With `plane_offsets`: where a plane's texture repeats on a 2D lattice (a wallpaper's motif),
    the lattice (two period vectors, to a fraction of a texel: `fit_lattice`) is estimated from the
    views' samples of the plane, every sample folded into one lattice cell by its exact spot
    (`Lattice.motif`: the mean relative detail at each phase), and a hole pixel no view saw gets
    its per-view inpainting times (1 + the motif at its phase): the hidden wallpaper continues the
    visible one in phase. A plane whose fold explains less than `lattice_min_r2` of its detail keeps
    the offset fill. False: the offset fill everywhere. On by the mean over three fits of
    configs/val.yaml (README "Object removal")."""
    behind_planes: bool = True
    """A footprint pixel lies on a surface plane only where the plane is behind the object there
    (its depth at least 0.97 of the full scene's rendered depth): what the object hid lies behind
    it. A table top in front of the sofa, a little higher than its seat, is a plane there too, and
    where its plane crossed the sofa's box in front of the seat the hole was painted as a shelf.
    False: every plane, wherever it meets the object's box (grown). On by the mean over three fits
    of configs/val.yaml."""
    lattice_seen: bool = True
    """With `lattice`: a hole pixel some view saw on a lattice plane gets the seen texture's shading
    (its blur of `offset_detail` texels) times (1 + the motif) too, instead of the seen texture
    (whose detail the views' pixels blur); False: the seen texture. On by the rule on the mean over
    three fits of configs/val.yaml (+0.02 dB: a margin one run hardly tells)."""
    light_shadow: bool = True
    """Lift the object's shadow as one point light casts it: the light's position is estimated from
    the data (`estimate_light_shadow`: the position whose shadow of the object, its Gaussians'
    occupancy, best explains the darkening of the planes around it; no light is read), and what of
    each plane the object lies on one side of is in that shadow (its segment to the light passes
    through the object) is brightened by the plane's lit-over-shadowed ratio next to the shadow's
    edge, in the kept Gaussians and in the training views the fill is fitted to. Unlike `deshadow`,
    a dark part of a plane outside the object's shadow (its own shading, another object's shadow,
    a dark plank) is left as it is. Where no light explains the darkening (the sofa and the bed on
    validation: their shadows fall mostly behind them) nothing is lifted. On by the mean over three
    fits of configs/val.yaml (README "Object removal")."""
    light_check: bool = True
    """With `light_shadow`: a found light is used only if it passes a check that reads no truth: its
    search, cross-validated in two folds (the planes' points split in halves, the light searched on
    each half), must explain at least the same 2 % more of the variance on the half it was not
    searched on (`LightShadow.r2_held`). A light that fits noise (the best of a search over ~300
    positions) explains nothing on new points. On by the rule on configs/val.yaml (three fits: the
    same figures, every table's light passes) and the six val-fixed rooms (one sofa light refused
    there, its removal nearer the truth inside and out; README "Object removal")."""
    light_cell: float = 0.006
    """With `light_shadow`: the object's occupancy cell, as a fraction of the scene's extent."""
    light_others: bool = True
    """With `light_shadow`: the other things near the object cast shadows too, and the removal leaves
    them. The kept, seen, opaque Gaussians off the object's surface planes in the box around it
    (another object, a chair at the table) are a second occupancy grid (`LightShadow.others`): a
    point whose segment to the light passes through it is not lifted, and a hole pixel no view saw
    that it shadows is darkened by the plane's shadowed-over-lit ratio (and, with
    `light_search_others`, they count in the light's search too). On since session 16 by the rule on
    configs/val.yaml's three fits, held on both val-fixed sets (README "Object removal")."""
    light_search_others: bool = True
    """With `light_shadow`: the light's search and each plane's lit and shadowed brightness count
    the shadows of those other things (the same Gaussians as `light_others`) beside the object's: a
    plane point is shadowed where its segment to the light passes through either. Without them a
    chair's shadow beside the table is unexplained darkening the search may fit with a wrong light.
    False: the object's shadow alone (session 17). Set on validation rooms; what it measured there
    is in README "Object removal"."""
    lattice_min_r2: float = 0.2
    """With `lattice`: the least fraction of the samples' detail variance (luminance, relative to a
    blur of `offset_detail` texels) the folded motif must explain for the lattice to be used."""
    footprint_sources_off: bool = True
    """The per-view inpainting takes no colour from the object's footprint (False: from every known
    pixel of the surface, as before)."""
    flat_seeds: bool = False
    """Seed Gaussians as discs in their plane (scale along the normal `flat_ratio` of the others);
    False: round, as before."""
    flat_ratio: float = 0.1
    """Thickness of a flat seed relative to its width."""
    repaint_cells: bool = False
    """Footprint pixels drawn mostly by the remaining Gaussians in the object's cells are inpainted
    too (what is pressed against the wall there may be left of it); False: kept as rendered. The
    four fill switches are chosen on configs/val.yaml (README "Object removal")."""
    residue: bool = True
    """The fill also drops what is left in the object's cells off every surface plane (a part of it
    its masks missed); needs `cluster`."""
    shading_fit: bool = True
    """With `plane_offsets`: a hole pixel no view saw on a surface plane starts from the plane's
    shading (`robust_shading`: a quadratic fitted to the seen texture, its shadows and highlights left
    out) instead of the per-view inpainting (which continues the hole's edge, the object's shadow
    there included); the lattice's motif or the offsets' detail is applied to it as before. On
    since session 10, with `exclusive_samples` and `shading_clip` (without them it painted val seed
    1's floor under the bed blue-white: 15.31 against 18.03 dB), by the rule on configs/val.yaml's
    three fits, held on its seeds 3-5 and the six val-fixed rooms (README "Object removal")."""
    shading_degree: int = 2
    """With `shading_fit`: the degree of the polynomial in the plane's texel coordinates (1: a
    plane's linear ramp, 2: quadratic)."""
    shading_clip: bool = True
    """With `shading_fit`: the shading is held, channel by channel, within `shading_low`..`shading_high`
    times the seen texels' mean (the ratios its robust rounds keep as the plane's own shading): a polynomial
    continued far past the seen part of a plane runs off. On by the rule (session 10)."""
    shading_low: float = 0.75
    """With `shading_fit`: a seen texel darker than this times the fitted shading is left out of
    the next round of its fit (a shadow, the object's own near the hole), and with `shading_clip`
    the shading is held above this times the kept texels' mean. 0.85 (with `shading_high` 1.2)
    lifts val.yaml's beds (the object's penumbra keeps their hidden wall and floor too dark), but
    was chosen on val.yaml and loses on the held-out rooms: kept at 0.75 (session 14, README
    "Object removal")."""
    shading_high: float = 1.35
    """With `shading_fit`: the same above (a highlight, another surface)."""
    shading_lum: bool = False
    """With `shading_fit`: the polynomial is fitted to the seen texels' luminance only, and the
    shading is the seen texels' mean colour scaled by it (a fit per channel, continued far past
    the seen part, can drift in hue: a brown floor turning blue)."""
    shading_light: bool = True
    """With `shading_fit`: a plane's shading is a colour times the shape of one point light's
    ambient + Lambert shading (a + c cos(to the light)) instead of a polynomial in its texel
    coordinates; the light and each plane's a : c are estimated from the brightness of the seen
    Gaussians on the object's surface planes across the whole scene (`estimate_light_lambert`:
    no truth read), the colour from the plane's seen texels. A floor darkens towards the walls, far
    from the light, where a polynomial fitted to the seen part near the room's centre runs on flat
    or bright. Where no light explains `light_min_gain` of the planes' brightness on held-out
    points, the polynomial is kept. False: the polynomial everywhere (sessions 10-22). On since
    session 23 by the held-out matrix (val-fixed rooms 100-105, both sizes; README "Object
    removal")."""
    light_min_gain: float = 0.05
    """With `shading_light`: the least held-out explained fraction (of the capped variance) of the
    planes' brightness for the light to be used."""
    scene_light: bool = False
    """With `shading_light`: the light is searched on the scene's large planes (up to `scene_planes`
    planes through all the kept, seen Gaussians, each holding at least `scene_plane_share` of them:
    the floor, the walls, the ceiling), then each of the object's planes gets its a : c with that
    light; where the scene's planes give no light (`light_min_gain`), the object's planes are
    searched as before (a sofa's floor and its one wall place the light poorly). False: the
    object's planes only (session 23); off by the held-out matrix (session 24, README "Object
    removal")."""
    shared_shape: bool = False
    """With `scene_light`: one ambient : Lambert ratio for every plane (one point light and one
    ambient light the same everywhere give every surface the same a : c, only its colour differs),
    fitted over the scene's planes with that light (`shared_lambert_shape`); False: each of the
    object's planes its own a : c. Off by the held-out matrix: the beds gain, the sofas and tables
    lose (session 24, README "Object removal")."""
    scene_planes: int = 6
    """With `scene_light`: how many of the scene's planes are searched for."""
    scene_plane_share: float = 0.05
    """With `scene_light`: the least share of the kept, seen Gaussians on one of the scene's planes."""
    exclusive_samples: bool = True
    """With `plane_offsets`: a training pixel is a sample of a plane's texture (and shading) only
    where no other plane lies within the match tolerance (4 %) of its depth: near the junction of
    the floor and a wall a pixel of either matches both, and was taken for the nearer match. On by
    the rule (session 10)."""
    one_side_planes: bool = True
    """A plane RANSAC finds around the object is one of the surfaces it stood on or against only
    where at most 10 % of the object's Gaussians lie beyond its tolerance on its minority side
    (the floor, a wall); a plane that cuts through the object (the table top in front of the bed,
    at the height of its headboard) is left out and the search goes on, so the wall behind takes
    its place among the `max_planes`. False: the first `max_planes` planes found, whatever they
    cut (the table top's plane was the bed's second surface, its band painted across the wall and
    the wall behind never found). On by the rule (session 11, README "Object removal")."""
    camera_side_planes: bool = True
    """A plane RANSAC finds around the object is one of the surfaces it hid only where the object
    stands on the side of it the training cameras look from (most of its Gaussians beyond the
    tolerance on the side of most camera centres): what the object hid lies behind it as the views
    see it. A plane the object stands behind or below (a table top beside a bed, above all but its
    headboard, seen from above while the bed lies under its height) is left out like one that cuts
    through it (`one_side_planes`), and the search goes on. On by the rule (session 13: val.yaml's
    three fits 20.272 -> 21.112 dB, README "Object removal")."""
    diffuse_fill: bool = True
    """The fine-tune fits only the hole's base colour (the SH DC band): the higher bands stay as
    they are (a seed's at zero, its colour the same from every side), so the per-view guesses of
    the hole's targets (each view inpainted on its own) are averaged, not fitted view by view.
    False: the higher bands are fitted too, at 3DGS's rate. On by the rule (session 13: val.yaml's
    three fits 21.112 -> 21.150 dB, the tables gaining, README "Object removal")."""
    stripes: bool = True
    """With `shading_fit`: where a plane's texture is made of stripes (floor planks, each its own
    tone along its length; wallpaper bands), a hole texel no view saw takes its stripe's tone: the
    seen texture's shading-relative brightness (blurred by `offset_detail` texels) averaged along
    rows of one texel across the stripe direction, the direction and the profile kept only where
    the rows of one half of the plane's samples predict the other half's (`plane_stripes`,
    `stripes_min_r2`). False: the shading alone, as before."""
    stripes_sigma: float = 12.0
    """With `stripes`: the scale (texels) of the blur whose brightness is left out before the rows
    are averaged (a plane's slow shading and shadows), so a row's tone is relative to its
    neighbours'."""
    stripes_min_r2: float = 0.1
    """With `stripes`: the held-out fraction of the shading-relative brightness the rows must
    explain for a plane's stripes to be used."""
    stripes_row: float = 0.0
    """With `stripes`: > 0: the stripes' profile used in the hole is binned again in rows of this
    many texels from the samples' own shading-relative brightness, each at its exact spot on the
    plane (unblurred), and used where it predicts the held-out half of the samples better than the
    one-texel rows do: a plank's dark seam, about a texel wide, continues under the object too.
    0: the one-texel rows of the texture blurred by `offset_detail` texels."""
    stripes_fine_min_r2: float = 0.05
    """With `stripes_row`: the held-out fraction of the samples' own brightness the fine rows must
    explain (lower than `stripes_min_r2`'s: a sample's brightness holds the texture's noise, which
    the blurred texture's does not)."""
    stripes_detail: bool = True
    """With `stripes`: a hole texel no view saw on a plane with stripes gets the offsets' copied
    detail on top of its stripe's tone; False: the tone alone (the fine profile, `stripes_row`,
    carries what is finer along the stripes)."""
    max_planes: int = 3
    """How many surface planes are searched for around the object."""
    plane_min_share: float = 0.10
    """A surface plane needs at least this share of the seen Gaussians around the object (the ring
    of `fit_planes`) within its tolerance. 0.15 until session 21: the second wall of the corner a
    bed stood in had just under that share, went unfound, and the bed's floor and that wall were
    painted wrong (README "Object removal"). Lower, the search would also take the plane of the chair
    seats around a table, which `opaque_planes` refuses."""
    opaque_planes: bool = True
    """A plane RANSAC finds around the object is one of its surfaces only where the views do not see
    through it: at most `opaque_behind` times its inliers of the seen Gaussians around the object lie
    behind it (farther than 2 tolerances on the side away from most training cameras, `opaque`). A
    floor or a wall hides what is behind it; the plane through a row of chair seats beside a table
    has the floor seen below it. On since session 21, with `plane_min_share` 0.10."""
    opaque_behind: float = 0.25
    """With `opaque_planes`: the most seen Gaussians behind a surface plane, as a share of its inliers."""
    residue_off: float = 1.5
    """With `residue`: a Gaussian in the object's cells is off the surface planes when farther from
    every one than this many plane tolerances (1 % of the scene's extent each). 1.5 since session
    20 (2.0 before: a bed's headboard standing 12 cm in front of the wall, which the field called
    wall, was taken for the wall and drawn there; README "Object removal")."""
    residue_grow: int = 0
    """With `residue`: the object's cells are grown by this many cells (26-connected) before its
    residue is sought in them: a part of the object its masks missed at its ends (a headboard's top,
    a bed's foot the features called wall) lies in cells next to the selection's, not in them.
    0: the selection's own cells (off by the rule, session 12: one cell lost val.yaml's three fits
    0.9 dB and a bed's outside 1.8 dB on one of them, README "Object removal")."""
    residue_colour: float = 0.2
    """With `residue`: the residue grown by colour. A kept, seen Gaussian off the surface planes (of
    the labels `residue_any_label` allows) within `residue_reach` of a Gaussian the removal takes
    (the selection, its residue, what this rule took in an earlier round), whose base colour
    differs from that neighbour's by less than this on every channel (0..1), goes too; up to
    `residue_rounds` rounds. The rest of a bed whose features called its foot wall, continuous
    with the selected part in place and colour; a real wall Gaussian beside it differs in colour.
    0: off (as before session 17). Set on the fill's targets in validation rooms (README "Object
    removal")."""
    residue_any_label: bool = True
    """With `residue_colour`: what the growth takes may carry any label but another object's (the
    groups `other_objects` finds, with `keep_others`' sizes: a chair at the table reaches out of the
    table's box); a sofa's arm the features called bed goes with it. False: only the object's label
    or its surfaces' (session 17's first version)."""
    residue_box: bool = False
    """With `residue`: what is left in the object's box (its selected Gaussians' bounds) off every
    surface plane, labelled the object or one of its surfaces, goes too, unless it joins another
    object (`residue_keep_others`): a part its masks missed beyond its cells (a bed's dark frame
    along its foot that the field called wall, beyond the selection's cells, left a dark blob on
    the filled floor). False: its cells only. Off: it takes the faint Gaussians under a table's
    top too, and the tables lose on the held-out matrix and on configs/val.yaml (session 24,
    README "Object removal")."""
    residue_keep_others: bool = True
    """With `residue`: what the residue rules would take stays where it is joined to another object
    (`other_objects`, with `keep_others`' sizes) through kept Gaussians off the surface planes, in
    26-connected cells of `residue_join_cell`: the legs of a chair at a table, which lie in the table's
    cells and which the field labels floor, belong to the chair's seat, not to the table. With
    `keep_others` they count as that object too, drawn as they are rather than painted over as the
    floor. False: the residue rules alone decide (session 18). Set on validation rooms (README
    "Object removal")."""
    residue_join_cell: float = 0.5
    """With `residue_keep_others`: the side of the cells that join a Gaussian to another object, in
    `light_cell`s. At a whole `light_cell` a table's leg that the field called chair, beside a chair,
    joined the chair, and a bed's wall-labelled part joined the room through the floaters off its
    planes; at half of it a chair's legs still join its seat. Set on validation rooms (README "Object removal")."""
    residue_rounds: int = 6
    """With `residue_colour`: rounds of the growth (each from what the last one took)."""
    residue_reach: float = 3.0
    """With `residue_colour`: the reach, in median nearest-neighbour spacings of the selection."""
    seed: int = 0
    """Seed of the sampled hole pixels, the plane fits and the view order."""


MASK_SOURCES = ("field", "crr")


def parse_options(items: Sequence[str], source: str = "--option") -> dict:
    """`name=value` strings as EditOptions fields of their types (booleans as true / false / 1 / 0);
    a ValueError naming `source` for an unknown name, a missing `=` or a value of the wrong type."""
    import dataclasses

    fields = {f.name for f in dataclasses.fields(EditOptions)}
    defaults = EditOptions()
    out: dict = {}
    for item in filter(None, (t.strip() for t in items)):
        name, sep, value = item.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or name not in fields:
            raise ValueError(f"{source}: expected name=value with an EditOptions field, got {item!r}")
        kind = type(getattr(defaults, name))
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"{source}: {name} expects true or false, got {value!r}")
            out[name] = value.lower() in ("true", "1")
        else:
            try:
                out[name] = kind(value)
            except ValueError:
                raise ValueError(f"{source}: {name} expects a {kind.__name__}, got {value!r}") from None
    return out


def check_options(o: EditOptions) -> None:
    if o.masks not in MASK_SOURCES:
        raise ValueError(f"--masks: expected 'field' or 'crr', got {o.masks!r}")
    if o.negatives not in ("vocabulary", "canonical"):
        raise ValueError(f"--negatives: expected 'vocabulary' or 'canonical', got {o.negatives!r}")
    if o.iterations < 0:
        raise ValueError(f"--iterations: expected a count >= 0, got {o.iterations}")
    if not 0.0 < o.max_fraction <= 1.0:
        raise ValueError(f"max_fraction: expected a fraction in (0, 1], got {o.max_fraction}")
    if not o.residue_off > 0:
        raise ValueError(f"residue_off: expected a distance > 0 (in plane tolerances), got {o.residue_off}")
    if o.bridge_reach < 0:
        raise ValueError(f"bridge_reach: expected a number of cells >= 0 (0: any), got {o.bridge_reach}")
    if o.residue_grow < 0:
        raise ValueError(f"residue_grow: expected a number of cells >= 0, got {o.residue_grow}")
    if not 0.0 <= o.residue_colour <= 1.0:
        raise ValueError(f"residue_colour: expected a colour difference in [0, 1] (0: off), got {o.residue_colour}")
    if o.residue_rounds < 0:
        raise ValueError(f"residue_rounds: expected a number of rounds >= 0, got {o.residue_rounds}")
    if not o.residue_join_cell > 0:
        raise ValueError(f"residue_join_cell: expected a cell side > 0 (in light_cells), got {o.residue_join_cell}")
    if not o.residue_reach > 0:
        raise ValueError(f"residue_reach: expected a reach > 0 (in spacings of the selection), got {o.residue_reach}")
    if o.opaque_behind < 0:
        raise ValueError(f"opaque_behind: expected a share of 0 or more, got {o.opaque_behind}")
    if not 0.0 < o.plane_min_share <= 1.0:
        raise ValueError(f"plane_min_share: expected a share in (0, 1], got {o.plane_min_share}")
    if o.max_planes < 1:
        raise ValueError(f"max_planes: expected at least 1, got {o.max_planes}")
    if not 0.0 < o.others_weight <= 1.0:
        raise ValueError(f"others_weight: expected a fraction in (0, 1], got {o.others_weight}")
    if not 0.0 <= o.light_min_gain <= 1.0:
        raise ValueError(f"light_min_gain: expected a fraction in 0..1, got {o.light_min_gain}")
    if o.scene_planes < 1:
        raise ValueError(f"scene_planes: expected at least 1, got {o.scene_planes}")
    if not 0.0 < o.scene_plane_share <= 1.0:
        raise ValueError(f"scene_plane_share: expected a share in (0, 1], got {o.scene_plane_share}")
    if o.shading_degree not in (1, 2):
        raise ValueError(f"shading_degree: expected 1 or 2, got {o.shading_degree}")
    if not 0.0 < o.shading_low < 1.0 < o.shading_high:
        raise ValueError(f"shading_low, shading_high: expected 0 < low < 1 < high, got {o.shading_low}, {o.shading_high}")
    if o.stripes_sigma < 0:
        raise ValueError(f"stripes_sigma: expected a blur in texels >= 0, got {o.stripes_sigma}")
    if o.stripes_row < 0:
        raise ValueError(f"stripes_row: expected a row width in texels > 0, or 0 (one-texel rows of the blurred texture), got {o.stripes_row}")
    if not o.stripes_min_r2 <= 1.0 or not o.stripes_fine_min_r2 <= 1.0:
        raise ValueError(f"stripes_min_r2, stripes_fine_min_r2: expected fractions <= 1, got {o.stripes_min_r2}, {o.stripes_fine_min_r2}")


@dataclass
class Selection:
    selected: np.ndarray  # [N] bool, the object
    counts: dict[str, int]  # how many each rule added, and the strays dropped
    seen_weight: np.ndarray  # [N] blending weight summed over the training pixels
    bridged: np.ndarray | None = None  # [N] bool: selected only because `cluster_bridges` joined their cluster


def _cells(means: np.ndarray, selected: np.ndarray, cell_fraction: float) -> np.ndarray:  # [N, 3] i64
    """Grid cells of every Gaussian: a fraction of the scene's 1..99-percentile extent, but no
    finer than twice the median spacing of the selected centres (so a sparse object stays one
    26-connected cluster)."""
    from scipy.spatial import cKDTree

    spread = np.percentile(means, 99, axis=0) - np.percentile(means, 1, axis=0)
    cell = float(spread.max()) * cell_fraction
    pts = means[selected]
    if len(pts) > 1:
        d, _ = cKDTree(pts).query(pts, k=2)
        cell = max(cell, 2.0 * float(np.median(d[:, 1])))
    return np.floor((means - means.min(0)) / max(cell, 1e-6)).astype(np.int64)


def _flat(cells: np.ndarray) -> np.ndarray:  # [M, 3] i64 -> [M] one integer per cell
    return (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]  # cells are >= 0 (`_cells`)


def grown_cells(cells: np.ndarray, selected: np.ndarray, grow: int) -> np.ndarray:  # [N] bool
    """Which Gaussians lie in the cells of the selected ones grown by `grow` cells (26-connected:
    every cell within `grow` steps along each axis)."""
    occupied = np.unique(cells[selected], axis=0)
    r = np.arange(-grow, grow + 1)
    steps = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    around = np.unique((occupied[:, None, :] + steps[None]).reshape(-1, 3), axis=0)
    around = around[(around >= 0).all(1)]  # cells are >= 0 (`_cells`); none lies below
    return np.isin(_flat(cells), _flat(around))


def colour_grown(means: np.ndarray, colours: np.ndarray, seeds: np.ndarray, candidates: np.ndarray,
                 radius: float, tau: float, rounds: int) -> np.ndarray:  # [N] bool
    """The `candidates` [N] bool reached from the `seeds` [N] bool in up to `rounds` steps, a step
    from a Gaussian to a candidate within `radius` of its centre whose colour (`colours` [N, C])
    differs from its own by less than `tau` on every channel; each round steps from what the last
    one took. Neither a seed nor a non-candidate is returned."""
    from scipy.spatial import cKDTree

    cand = np.flatnonzero(candidates & ~seeds)
    taken = np.zeros(len(means), bool)
    front = np.flatnonzero(seeds)
    if not len(cand) or not len(front) or rounds <= 0:
        return taken
    tree = cKDTree(means[cand])
    for _ in range(rounds):
        lists = tree.query_ball_point(means[front], radius)
        src = np.repeat(front, [len(x) for x in lists])
        dst = cand[np.concatenate([np.asarray(x, np.int64) for x in lists])]
        ok = ~taken[dst] & (np.abs(colours[dst] - colours[src]).max(1) < tau)
        front = np.unique(dst[ok])
        if not len(front):
            break
        taken[front] = True
    return taken


def _groups(cells: np.ndarray, members: np.ndarray) -> np.ndarray:  # [N] i64: -1 off `members`
    """The 26-connected group of the cells the `members` occupy that each member lies in."""
    from scipy import ndimage

    out = np.full(len(cells), -1, np.int64)
    if not members.any():
        return out
    ijk = cells[members]
    ijk = ijk - ijk.min(0)
    grid = np.zeros(tuple(ijk.max(0) + 1), bool)
    grid[tuple(ijk.T)] = True
    labels, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    out[members] = labels[tuple(ijk.T)] - 1
    return out


def other_objects(means: np.ndarray, labels: np.ndarray, kept: np.ndarray, exclude: set, cell: float,
                  min_count: float = 0.0, box: tuple[np.ndarray, np.ndarray] | None = None,
                  min_outside: float = 0.0) -> np.ndarray:  # [N] bool
    """The `kept` Gaussians the field labels none of the classes in `exclude` (the object's, its
    surfaces'), in 26-connected groups of cells of side `cell` holding at least `min_count` of them
    and with at least `min_outside` of them outside `box` (lo, hi): another object is a sizeable
    group that reaches out of the object's box (a chair behind a table, its back beside it); a few
    of the object's own Gaussians the field labels another class (a table leg's called chair) lie
    in small groups, and what is left of the object in larger ones lies inside its box."""
    other = kept & ~np.isin(labels, sorted(exclude))
    if (min_count > 0 or (box is not None and min_outside > 0)) and other.any():
        g = _groups(np.floor((means - means.min(0)) / max(cell, 1e-9)).astype(np.int64), other)[other]
        size = np.bincount(g).astype(np.float64)
        ok = size >= min_count
        if box is not None and min_outside > 0:
            out = ~np.all((means[other] >= box[0]) & (means[other] <= box[1]), axis=1)
            ok &= np.bincount(g, out.astype(np.float64), minlength=len(size)) >= min_outside * size
        other[np.flatnonzero(other)[~ok[g]]] = False
    return other


def off_surfaces(dist: np.ndarray, tol: float, off: float) -> np.ndarray:  # [P, N] -> [N] bool
    """Off every surface plane: farther than `off` plane tolerances `tol` from each (`dist` [P, N],
    the Gaussians' distances to the P planes)."""
    return dist.min(0) > off * tol


def bridged_on_surfaces(bridged: np.ndarray, dist: np.ndarray, tol: float, off: float) -> np.ndarray:  # [N] bool
    """The Gaussians selected only through the bridges (`bridged` [N] bool) that lie on a surface
    plane: not `off_surfaces` of their distances `dist` [P, N]. They stay with the surface."""
    return bridged & ~off_surfaces(dist, tol, off)


def cell_residue(dist: np.ndarray, tol: float, off: float, in_cells: np.ndarray, drop: np.ndarray,
                 ok_label: np.ndarray) -> np.ndarray:  # [N] bool
    """The residue rule's first part: the Gaussians in the object's cells (`in_cells`) not already
    dropped, off the surface planes (`off_surfaces` of their distances `dist` [P, N]) and with a
    label the removal may take (`ok_label`: the object's class or one of its surfaces')."""
    return in_cells & off_surfaces(dist, tol, off) & ~drop & ok_label


def box_residue(means: np.ndarray, lo: np.ndarray, hi: np.ndarray, taken: np.ndarray, off_planes: np.ndarray,
                ok_label: np.ndarray) -> np.ndarray:  # [N] bool
    """`residue_box`: the Gaussians not `taken` inside the object's box `lo`..`hi` (its selected
    Gaussians' bounds), off every surface plane (`off_planes`) and of a label it may take
    (`ok_label`: the object's, its surfaces')."""
    return np.all((means >= lo) & (means <= hi), axis=1) & ~taken & off_planes & ok_label


def joined_to_others(means: np.ndarray, labels: np.ndarray, drop: np.ndarray, off_planes: np.ndarray,
                     exclude: set, cell: float, min_count: float = 0.0,
                     box: tuple[np.ndarray, np.ndarray] | None = None, min_outside: float = 0.0) -> np.ndarray:
    """[N] bool: the Gaussians off the surface planes and not dropped (`drop` [N] bool) that lie in
    one 26-connected group of cells of side `cell` with another object (`other_objects` among them,
    with `min_count`, `box`, `min_outside`): whatever label the field gave them, they are part of
    that object (a chair's legs the field called floor)."""
    pool = off_planes & ~drop
    others = other_objects(means, labels, pool, exclude, cell, min_count, box, min_outside)
    if not others.any():
        return np.zeros(len(means), bool)
    g = _groups(np.floor((means - means.min(0)) / max(cell, 1e-9)).astype(np.int64), pool)
    return pool & np.isin(g, np.unique(g[others]))


def _largest_cluster(cells: np.ndarray, selected: np.ndarray, bridges: np.ndarray | None = None) -> np.ndarray:
    """[N] bool: the selected Gaussians of the largest 26-connected cluster of the cells they occupy
    (with `bridges` [N] bool, the cells those occupy join clusters too; the cluster's size still
    counts only the selected)."""
    groups = _groups(cells, selected if bridges is None else selected | bridges)
    return selected & (groups == np.bincount(groups[selected]).argmax())


def select_object(geom: Geometry, latent_sel: np.ndarray,  # [N] bool, rule 1
                  masks: Sequence[tuple[Camera, Tensor]],  # (camera, [H, W] bool) per training view
                  options: EditOptions, labelled: np.ndarray | None = None) -> Selection:
    """The object's Gaussians by the three rules of the module docstring. `labelled` [N] bool: the
    Gaussians the field labels the object's class (the bridges of `options.cluster_bridges`)."""
    latent_sel = np.asarray(latent_sel, bool)
    votes = blend_votes(geom, [(cam, m.long()) for cam, m in masks], 2).numpy()  # [N, (outside, inside)]
    seen = votes.sum(1)
    footprint = np.zeros_like(latent_sel)
    if options.footprint:
        footprint = (seen >= options.min_seen_weight) & (votes[:, 1] > options.inside_fraction * seen)
    union = latent_sel | footprint
    counts = {"latent": int(latent_sel.sum()), "footprint": int((footprint & ~latent_sel).sum())}
    means = geom.means.detach().double().numpy()
    if options.cluster and union.any():
        cells = _cells(means, union, options.cell_fraction)
        bridges = None
        if options.cluster_bridges:
            if labelled is None:
                raise ValueError("select_object: cluster_bridges needs the Gaussians the field labels the object (labelled)")
            plain = _largest_cluster(cells, union)
            bridges = np.asarray(labelled, bool) & ~union
            if options.bridge_reach > 0:
                bridges &= grown_cells(cells, plain, options.bridge_reach)
        kept = _largest_cluster(cells, union, bridges)
        bridged = kept & ~plain if bridges is not None else None
        counts["strays_dropped"] = int((union & ~kept).sum())
        occupied = np.unique(cells[kept], axis=0)
        in_cells = np.isin(_flat(cells), _flat(occupied))
        inside = in_cells & (seen < options.min_seen_weight) & ~kept
        counts["cluster"] = int(inside.sum())
        selected = kept | inside
    else:
        counts["strays_dropped"], counts["cluster"] = 0, 0
        selected, bridged = union, None
    if bridged is not None:
        counts["bridged"] = int(bridged.sum())
    counts["total"] = int(selected.sum())
    return Selection(selected, counts, seen, bridged)


@dataclass
class FillResult:
    arrays: dict[str, np.ndarray]  # the edited scene: GEOMETRY + latents
    counts: dict[str, int] = field(default_factory=dict)
    loss: list[float] = field(default_factory=list)


def fit_planes(points: np.ndarray, tol: float, min_inliers: int, max_planes: int = 3,
               rng: np.random.Generator | None = None, trials: int = 256,
               accept: Callable[[np.ndarray, float], bool] | None = None,
               rejected: list | None = None) -> list[tuple[np.ndarray, float]]:
    """Up to `max_planes` planes (unit normal n, offset d: n.x + d = 0) found one after another by
    RANSAC in `points` [P, 3], each with at least `min_inliers` points within `tol`, refined by a
    least-squares fit of its inliers. `accept(n, d)`: a plane it refuses is not kept (appended to
    `rejected`), its inliers leave the search all the same and the search goes on (it stops at
    the refusal after `max_planes` of them)."""
    rng = rng or np.random.default_rng(0)
    rest = np.asarray(points, np.float64)
    planes: list[tuple[np.ndarray, float]] = []
    refused = 0
    while len(planes) < max_planes and refused <= max_planes:
        if len(rest) < max(min_inliers, 3):
            break
        idx = rng.integers(0, len(rest), (trials, 3))
        a, b, c = rest[idx[:, 0]], rest[idx[:, 1]], rest[idx[:, 2]]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-12
        if not ok.any():
            break
        n, a = n[ok] / norm[ok, None], a[ok]
        d = -np.sum(n * a, 1)
        inliers = np.abs(rest @ n.T + d) < tol  # [P, trials]
        best = int(inliers.sum(0).argmax())
        inl = inliers[:, best]
        if inl.sum() < min_inliers:
            break
        P = rest[inl]
        centre = P.mean(0)
        normal = np.linalg.svd(P - centre, full_matrices=False)[2][2]
        offset = -float(normal @ centre)
        if accept is None or accept(normal, offset):
            planes.append((normal, offset))
        else:
            refused += 1
            if rejected is not None:
                rejected.append((normal, offset))
        rest = rest[np.abs(rest @ normal + offset) >= tol]
    return planes


def one_sided(points: np.ndarray, n: np.ndarray, d: float, tol: float = 0.0, minority: float = 0.1) -> bool:
    """Whether the object's `points` [M, 3] lie on one side of the plane n.x + d = 0: at most
    `minority` of them farther than `tol` from it on the side fewer lie on (a floor or a wall the
    object stood on or against; a table top at the height of its headboard cuts through it)."""
    side = np.asarray(points, np.float64) @ n + d
    return min(float((side > tol).mean()), float((side < -tol).mean())) <= minority


def camera_side(points: np.ndarray, n: np.ndarray, d: float, centres: np.ndarray, tol: float = 0.0) -> bool:
    """Whether the object's `points` [M, 3] stand on the side of the plane n.x + d = 0 that most
    camera `centres` [V, 3] are on (counting the points farther than `tol` from it; True when none
    is): a floor or a wall the object hid from the views lies behind it, seen from there."""
    side = np.asarray(points, np.float64) @ n + d
    above, below = int((side > tol).sum()), int((side < -tol).sum())
    if above == below:
        return True
    cams = np.asarray(centres, np.float64) @ n + d
    return (above > below) == (int((cams > 0).sum()) >= int((cams < 0).sum()))


def opaque(points: np.ndarray, n: np.ndarray, d: float, centres: np.ndarray, tol: float, behind: float) -> bool:
    """Whether the plane n.x + d = 0 hides what lies behind it in the seen `points` [P, 3] around
    the object: at most `behind` times its inliers (within `tol`) lie farther than 2 `tol` from it
    on the side away from most camera `centres` [V, 3] (a floor, a wall; not a plane through chair
    seats, with the floor seen below it)."""
    side = np.asarray(points, np.float64) @ n + d
    if len(centres) and int((np.asarray(centres, np.float64) @ n + d > 0).sum()) * 2 < len(centres):
        side = -side
    return int((side < -2 * tol).sum()) <= behind * int((np.abs(side) < tol).sum())


def _rays(cam: Camera) -> tuple[np.ndarray, np.ndarray]:  # origin [3], directions [H, W, 3] (unit camera z)
    K = cam.K.double().numpy()
    c2w = np.linalg.inv(cam.viewmat.double().numpy())
    v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    d_cam = np.stack([x, y, np.ones_like(x)], -1)
    return c2w[:3, 3], d_cam @ c2w[:3, :3].T


def plane_depths(cam: Camera, planes, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """[P, H, W] z-depth at which each pixel's ray meets each plane inside the box lo..hi (inf
    elsewhere; lo, hi [3] or [P, 3], a box per plane)."""
    o, d = _rays(cam)
    out = np.full((len(planes), cam.height, cam.width), np.inf)
    for k, (n, off) in enumerate(planes):
        denom = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -(o @ n + off) / denom
        p = o + t[..., None] * d
        lo_k, hi_k = (lo[k], hi[k]) if np.ndim(lo) == 2 else (lo, hi)
        inside = np.all((p >= lo_k) & (p <= hi_k), -1) & (t > 0.05) & np.isfinite(t)
        out[k][inside] = t[inside]
    return out


@dataclass
class PlaneTexture:
    """The colour of one surface plane in its own 2D coordinates: the seen Gaussians on it splatted
    into a grid, the cells none covers (the hole the object left) inpainted in 2D."""

    origin: np.ndarray  # [3] a point of the plane
    axes: np.ndarray  # [2, 3] orthonormal in-plane directions
    cell: float  # metres per texel
    image: np.ndarray  # [h, w, 3] u8

    def lookup(self, pts: np.ndarray) -> np.ndarray:  # [M, 3] world points on the plane -> [M, 3] u8
        uv = (pts - self.origin) @ self.axes.T / self.cell
        i = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, self.image.shape[0] - 1)
        j = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, self.image.shape[1] - 1)
        return self.image[i, j]


def plane_texture(cv2, plane, planes, means: np.ndarray, rgb: np.ndarray, opac: np.ndarray, scales: np.ndarray,
                  member: np.ndarray,
                  tol: float, lo: np.ndarray, hi: np.ndarray, cell: float, radius: float) -> PlaneTexture | None:
    """The texture of `plane` over the box lo..hi from the `member` Gaussians lying on it (nearest
    to it of all `planes`, within 2 tol): their DC colours, opacity-weighted, spread over the texels
    around each centre (`scales` [N]: log of a Gaussian's mean scale), Telea-inpainted where none
    reaches (None when none lies on it)."""
    n, off = plane
    dist = np.stack([np.abs(means @ pn + pd) for pn, pd in planes])
    k = next(i for i, (pn, pd) in enumerate(planes) if pn is n)
    on = member & (dist[k] < 2 * tol) & (dist.argmin(0) == k)
    if on.sum() < 3:
        return None
    origin, axes, (h, w) = _plane_frame(n, off, lo, hi, cell, cap=2048)
    i, j, ok = _texel((means[on] - origin) @ axes.T / cell, h, w)
    acc = np.zeros((h * w, 3))
    wsum = np.zeros(h * w)
    flat = i[ok] * w + j[ok]
    np.add.at(acc, flat, rgb[on][ok] * opac[on][ok, None])
    np.add.at(wsum, flat, opac[on][ok])
    # normalised convolution: each centre spread over the texels around it (the Gaussians are
    # sparser than the texels), the texels no Gaussian reaches left to the inpainting
    sigma = max(1.0, 0.5 * float(np.median(np.exp(scales[on]))) / cell)
    acc = cv2.GaussianBlur(acc.reshape(h, w, 3), (0, 0), sigma)
    wsum = cv2.GaussianBlur(wsum.reshape(h, w), (0, 0), sigma)
    img = acc / np.maximum(wsum, 1e-9)[..., None]
    img8 = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    empty = (wsum < 0.05 * float(np.median(wsum[wsum > 0]))).astype(np.uint8)
    if empty.all():
        return None
    if empty.any():
        img8 = cv2.inpaint(img8, empty, radius, cv2.INPAINT_TELEA)
    return PlaneTexture(origin, axes, cell, img8)


def _correlate(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """c[o] = sum_p a[p] b[p + o] for every offset o of two [h, w] arrays, zero outside; centred:
    offset (dy, dx) at index (h - 1 + dy, w - 1 + dx)."""
    h, w = a.shape
    fa = np.fft.rfft2(a, (2 * h, 2 * w))
    fb = np.fft.rfft2(b, (2 * h, 2 * w))
    c = np.fft.irfft2(np.conj(fa) * fb, (2 * h, 2 * w))
    return np.roll(c, (h - 1, w - 1), (0, 1))[:2 * h - 1, :2 * w - 1]


def _masked_ncc(lum: np.ndarray, known: np.ndarray, min_overlap: float) -> np.ndarray:
    """The masked normalised autocorrelation [2h - 1, 2w - 1] of `lum` [h, w] over its `known`
    texels (offset (dy, dx) at index (h - 1 + dy, w - 1 + dx); -1 where the overlap is below
    `min_overlap` of the known texels)."""
    m = known.astype(np.float64)
    x = (lum - lum[known].mean()) * m
    num = _correlate(x, x)
    e1, e2 = _correlate(x * x, m), _correlate(m, x * x)
    overlap = _correlate(m, m)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((overlap > min_overlap * m.sum()) & (e1 > 0) & (e2 > 0), num / np.sqrt(e1 * e2), -1.0)


def dominant_offsets(image: np.ndarray, known: np.ndarray, count: int = 8, min_shift: int = 3,
                     min_overlap: float = 0.25) -> list[tuple[int, int, float]]:
    """The `count` offsets (dy, dx, score) along which `image` [h, w, C] best repeats itself over
    its `known` [h, w] texels: local maxima of the masked normalised autocorrelation of its
    luminance (He & Sun's statistics of patch offsets, at the texel level), at least `min_shift`
    texels from zero and with at least `min_overlap` of the known texels overlapping."""
    from scipy import ndimage

    if known.sum() < 16:
        return []
    ncc = _masked_ncc(np.asarray(image, np.float64).mean(-1), known, min_overlap)
    h, w = known.shape
    dy, dx = np.mgrid[-(h - 1):h, -(w - 1):w]
    # true local maxima only (not the slope of the central lobe cut off at min_shift)
    peak = (ncc == ndimage.maximum_filter(ncc, size=5)) & (ncc > 0.1)
    peak &= np.maximum(np.abs(dy), np.abs(dx)) >= min_shift
    order = np.argsort(-ncc[peak])[:count]
    return [(int(a), int(b), float(c)) for a, b, c in zip(dy[peak][order], dx[peak][order], ncc[peak][order])]


def planes_behind(pd: np.ndarray, front: np.ndarray, footprint: np.ndarray, ratio: float = 0.97) -> np.ndarray:
    """`pd` [P, H, W] (the planes' depths, `plane_depths`) with inf where a `footprint` pixel's
    plane lies in front of what the full scene shows there (depth below `ratio` x `front` [H, W]):
    the surface an object hid is behind it (`behind_planes`)."""
    return np.where((pd < ratio * front[None]) & footprint[None], np.inf, pd)


@dataclass
class Lattice:
    """A 2D lattice of a plane texture: `basis` [2, 2], its rows the two period vectors in texel
    (u, v) = (column, row) coordinates; `r2` the fraction of the samples' detail its fold explains;
    `motif` [C, B, B] the mean relative detail at each phase (bins of the lattice cell)."""

    basis: np.ndarray
    r2: float
    motif: np.ndarray | None = None

    def phase(self, uv: np.ndarray) -> np.ndarray:  # [M, 2] texel coordinates -> [M, 2] in [0, 1)
        return np.mod(uv @ np.linalg.inv(self.basis), 1.0)

    def at(self, uv: np.ndarray) -> np.ndarray:  # [M, 2] -> [M, C]: the motif, bilinear, periodic
        b = self.motif.shape[-1]
        f = self.phase(uv) * b - 0.5
        i0 = np.floor(f).astype(np.int64)
        t = f - i0
        out = 0.0
        for di in (0, 1):
            for dj in (0, 1):
                wt = (t[:, 0] if di else 1 - t[:, 0]) * (t[:, 1] if dj else 1 - t[:, 1])
                out = out + wt[:, None] * self.motif[:, (i0[:, 0] + di) % b, (i0[:, 1] + dj) % b].T
        return out


def _fold(phase: np.ndarray, values: np.ndarray, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-bin mean [C, B, B] and count [B, B] of `values` [M, C] at `phase` [M, 2] in [0, 1)."""
    k = np.minimum((phase * bins).astype(np.int64), bins - 1)
    flat = k[:, 0] * bins + k[:, 1]
    count = np.bincount(flat, minlength=bins * bins).astype(np.float64)
    sums = np.stack([np.bincount(flat, values[:, c], minlength=bins * bins) for c in range(values.shape[1])])
    return (sums / np.maximum(count, 1.0)).reshape(-1, bins, bins), count.reshape(bins, bins)


def fold_r2(basis: np.ndarray, uv: np.ndarray, values: np.ndarray, bins: int = 12) -> float:
    """The fraction of the variance of `values` [M] (zero-mean detail) that their mean at each
    phase of the lattice `basis` explains (1: the detail repeats exactly on the lattice)."""
    try:
        inv = np.linalg.inv(basis)
    except np.linalg.LinAlgError:
        return 0.0
    mean, count = _fold(np.mod(uv @ inv, 1.0), values[:, None], bins)
    total = float(((values - values.mean()) ** 2).sum())
    return float((count * (mean[0] - values.mean()) ** 2).sum() / max(total, 1e-12))


def _reduce(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lagrange-Gauss reduction: the shortest basis of the lattice spanned by a and b."""
    if a @ a > b @ b:
        a, b = b, a
    for _ in range(32):
        mu = round(float(a @ b) / float(a @ a))
        if mu == 0:
            break
        b = b - mu * a
        if b @ b < a @ a:
            a, b = b, a
    return a, b


def _subtexel_peaks(img: np.ndarray, threshold: float, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Local maxima of `img` [H, W] above `threshold` (a `size` window) as offsets (u, v) from its
    centre (H // 2, W // 2), refined to a fraction of a pixel by a parabola through each one's
    neighbours, and their values."""
    from scipy import ndimage

    pk = (img == ndimage.maximum_filter(img, size=size)) & (img > threshold)
    pk[:, :1] = pk[:, -1:] = pk[:1, :] = pk[-1:, :] = False
    ys, xs = np.nonzero(pk)
    c = img[ys, xs]

    def vertex(l, r):  # sub-pixel offset of the vertex of the parabola through (-1, l), (0, c), (1, r)
        den = l - 2 * c + r
        return np.where(den < 0, 0.5 * (l - r) / np.where(den < 0, den, -1.0), 0.0).clip(-0.5, 0.5)

    fy, fx = vertex(img[ys - 1, xs], img[ys + 1, xs]), vertex(img[ys, xs - 1], img[ys, xs + 1])
    return np.stack([xs - img.shape[1] // 2 + fx, ys - img.shape[0] // 2 + fy], 1), c


def _one_of_each_pair(pts: np.ndarray) -> np.ndarray:  # offsets come in +- pairs: keep one
    return (pts[:, 1] > 0) | ((pts[:, 1] == 0) & (pts[:, 0] > 0))


def fit_lattice(detail: np.ndarray, known: np.ndarray, uv: np.ndarray, values: np.ndarray,
                min_period: float = 2.5, min_repeats: int = 50, min_overlap: float = 0.25,
                max_samples: int = 200_000, candidates: int = 12, starts: int = 3,
                rng: np.random.Generator | None = None) -> Lattice | None:
    """The 2D lattice the plane's texture repeats on, or None: the basis whose fold of the samples
    (`uv` [M, 2] their exact texel coordinates, `values` [M] their detail) into one lattice cell
    explains most of their variance (`fold_r2`). Candidates from `detail` [h, w] (the texture's
    luminance detail on its `known` texels): every reduced basis spanned by two of the `candidates`
    shortest peaks of its masked autocorrelation (offsets) and by two of the 8 strongest peaks of
    its power spectrum (reciprocal vectors), all refined to a fraction of a texel by a parabola;
    the `starts` best, each tried with its index-2 sublattices (a centred lattice's peaks are weaker
    than its conventional cell's), are polished by Nelder-Mead on the fold. Periods shorter than
    `min_period` texels and cells seen fewer than `min_repeats` times (their area against the known
    texels': a cell near the texture's size would only copy it) are not lattices."""
    from scipy.optimize import minimize

    h, w = known.shape
    if known.sum() < 64 or len(uv) < 256:
        return None
    if len(uv) > max_samples:
        pick = (rng or np.random.default_rng(0)).choice(len(uv), max_samples, replace=False)
        uv, values = uv[pick], values[pick]
    values = values - values.mean()
    max_area = float(known.sum()) / min_repeats
    quick = lambda B: fold_r2(B, uv[::4], values[::4])  # noqa: E731  candidates ranked on a quarter

    def valid(B):
        return np.hypot(*B[0]) >= min_period and 1e-6 < abs(np.linalg.det(B)) <= max_area

    bases = []
    ncc = _masked_ncc(np.asarray(detail, np.float64), known, min_overlap)
    pts, _ = _subtexel_peaks(ncc, 0.1, 3)
    pts = pts[_one_of_each_pair(pts) & (np.hypot(*pts.T) >= min_period)]
    pts = pts[np.argsort(np.hypot(*pts.T))][:candidates]
    for i, a in enumerate(pts):
        for b in pts[i + 1:]:
            if abs(a[0] * b[1] - a[1] * b[0]) > 0.5 * np.hypot(*a) * np.hypot(*b):
                bases.append(np.stack(_reduce(a, b)))
    pad = 4  # the spectrum zero-padded 4x: its peaks to a quarter of a frequency bin, then the parabola
    power = np.fft.fftshift(np.abs(np.fft.fft2(np.where(known, detail, 0.0), (pad * h, pad * w))) ** 2)
    freq, strength = _subtexel_peaks(power / max(float(power.max()), 1e-30), 0.05, 5)
    freq = freq / np.array([pad * w, pad * h])  # cycles per texel
    f = np.hypot(*freq.T)
    keep = _one_of_each_pair(freq) & (f < 1.0 / min_period) & (f > 2.0 / min(h, w))
    freq = freq[keep][np.argsort(-strength[keep])][:8]
    for i, a in enumerate(freq):
        for b in freq[i + 1:]:
            K = np.stack([a, b])
            if abs(np.linalg.det(K)) > 0.3 * np.hypot(*a) * np.hypot(*b):
                bases.append(np.stack(_reduce(*np.linalg.inv(K).T)))  # the real basis of reciprocal K
    bases = [B for B in bases if valid(B)]
    if not bases:
        return None
    best, best_r2 = None, -1.0
    tried: list[np.ndarray] = []
    for B in sorted(bases, key=quick, reverse=True):
        if any(np.abs(B @ np.linalg.inv(T) - np.round(B @ np.linalg.inv(T))).max() < 0.05
               and abs(abs(np.linalg.det(B)) - abs(np.linalg.det(T))) < 0.05 * abs(np.linalg.det(T)) for T in tried):
            continue  # the same lattice as one tried
        tried.append(B)
        a, b = B
        subs = [np.stack(_reduce(*S)) for S in (np.stack([a / 2, b]), np.stack([a, b / 2]), np.stack([(a + b) / 2, b]))]
        B = max([B] + [S for S in subs if valid(S)], key=quick)
        res = minimize(lambda x: -fold_r2(x.reshape(2, 2), uv[::2], values[::2]), B.ravel(), method="Nelder-Mead",
                       options={"initial_simplex": B.ravel() + np.vstack([np.zeros(4), 0.05 * np.eye(4)]),
                                "xatol": 1e-3, "fatol": 1e-5, "maxiter": 400})
        B = np.stack(_reduce(*res.x.reshape(2, 2)))
        r2 = fold_r2(B, uv, values) if valid(B) else -1.0
        if r2 > best_r2:
            best, best_r2 = B, r2
        if len(tried) == starts:
            break
    return None if best is None else Lattice(best, best_r2)


def offset_fill(image: np.ndarray, known: np.ndarray, need: np.ndarray, offsets, passes: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Fill the `need` texels of `image` [h, w, C] (float) that are not `known` by the weighted mean
    of the texels one dominant offset away (weight: the offset's score squared), pass after pass so
    that a texel far inside takes what its neighbours were given. Returns (image, filled [h, w] bool)."""
    out = np.asarray(image, np.float64).copy()
    avail = known.copy()
    todo = need & ~known
    h, w = known.shape
    for _ in range(passes):
        if not todo.any():
            break
        acc = np.zeros_like(out)
        wsum = np.zeros((h, w))
        for dy, dx, score in offsets:
            # the texel p takes the texel p + (dy, dx)
            ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
            xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
            src = avail[ys, xs] & todo[yd, xd]
            wt = score * score * src
            acc[yd, xd] += wt[..., None] * out[ys, xs]
            wsum[yd, xd] += wt
        got = todo & (wsum > 0)
        if not got.any():
            break
        out[got] = acc[got] / wsum[got][:, None]
        avail |= got
        todo &= ~got
    return out, avail


def sharp_samples(spots: np.ndarray, colours: np.ndarray, known: np.ndarray, sigma: float,
                  fallback: np.ndarray) -> np.ndarray:
    """A texture [h, w, C] from scattered samples (`spots` [M, 2]: (u, v) = (column, row) texel
    coordinates, `colours` [M, C]): at each `known` texel the mean of the samples within one texel
    of its centre weighted by a Gaussian of `sigma` texels; `fallback` [h, w, C] where none is near
    (and at the texels not known)."""
    from scipy.spatial import cKDTree

    out = np.asarray(fallback, np.float64).copy()
    ys, xs = np.nonzero(known)
    if len(spots) == 0 or len(ys) == 0:
        return out
    dist, idx = cKDTree(spots).query(np.stack([xs, ys], 1).astype(np.float64), k=8, distance_upper_bound=1.0)
    near = np.isfinite(dist)
    wt = np.where(near, np.exp(-0.5 * (np.where(near, dist, 0.0) / max(sigma, 1e-3)) ** 2), 0.0)
    total = wt.sum(1)
    got = total > 1e-3
    mean = (wt[..., None] * colours[np.where(near, idx, 0)]).sum(1) / np.maximum(total, 1e-12)[:, None]
    out[ys[got], xs[got]] = mean[got]
    return out


def _texel(uv: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane coordinates in texels [M, 2] (u = column, v = row) -> (row, column, inside the h x w
    texture) of the nearest texel."""
    i, j = np.round(uv[:, 1]).astype(np.int64), np.round(uv[:, 0]).astype(np.int64)
    return i, j, (i >= 0) & (i < h) & (j >= 0) & (j < w)


def _plane_frame(n: np.ndarray, off: float, lo: np.ndarray, hi: np.ndarray, cell: float, cap: int = 1024):
    """(origin [3], axes [2, 3], (h, w)) of a texel grid on the plane n.x + off = 0 over the box
    lo..hi (origin: the plane point at the box's lowest (u, v)), at most `cap` texels a side."""
    a = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    axes = np.stack([e1, np.cross(n, e1)])
    corners = np.array([[x, y, zz] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for zz in (lo[2], hi[2])])
    uv_c = corners @ axes.T
    origin = -off * n + axes.T @ uv_c.min(0)
    size = np.ceil((uv_c.max(0) - uv_c.min(0)) / cell).astype(np.int64) + 1
    return origin, axes, (int(min(size[1], cap)), int(min(size[0], cap)))


def _inpaint_by_surface(cv2, target: np.ndarray, hole: np.ndarray, surface: np.ndarray,  # [H, W] i64, -1 none
                        known_surface: np.ndarray, radius: float, footprint: np.ndarray | None = None) -> np.ndarray:
    """Inpaint the hole of each surface from the known pixels of the same surface only (the floor
    from the floor, the wall from the wall: no smear across the edge between them), never from the
    object's `footprint` (what is drawn there may be left of it); hole pixels of no surface from
    everything known."""
    out = target.copy()
    source = ~hole if footprint is None else ~(hole | footprint)
    for k in np.unique(surface[hole]):
        mine = hole & (surface == k)
        known = (known_surface == k) & source if k >= 0 else ~hole
        if not known.any():
            known = ~hole
        filled = cv2.inpaint(np.ascontiguousarray(target), (~known).astype(np.uint8), radius, cv2.INPAINT_TELEA)
        out[mine] = filled[mine]
    return out


def _plane_pixels(depths: np.ndarray, depth: np.ndarray, alpha: np.ndarray, tol: float, min_alpha: float,
                  allowed: np.ndarray, exclusive: bool = False) -> np.ndarray:  # [H, W] i64: the plane each pixel lies on, -1 none
    """The plane (of `depths` [P, H, W], each plane's depth along the pixel's ray) that each
    `allowed` pixel's rendered surface lies on: `depth` / `alpha` within `tol` of it, relative, where
    `alpha` >= `min_alpha`. `exclusive`: and no other plane within `tol` (near two planes' junction a
    pixel of either matches both).
    The rasteriser's `depth` is already divided by alpha (this was written for an undivided one), so
    the test holds where a pixel is nearly covered, or where its depth lies in front of the plane by
    about its missing alpha (the blended depth of a surface's Gaussians sits a few per cent in front
    of it). Found in session 16 and measured: the depth as it is, with `min_alpha` alone deciding
    coverage, loses on val.yaml (the fill's targets in the training views: the sofa 23.06 -> 16.08
    dB, its wall texture's shading off; README "Object removal"), so the plane textures' samples and
    the lifted shadows keep this test."""
    z = depth / np.maximum(alpha, 1e-6)
    rel = np.abs(depths - z[None]) / np.maximum(z[None], 1e-3)
    ok = (rel.min(0) < tol) & (alpha >= min_alpha) & allowed
    if exclusive and len(depths) > 1:
        ok &= np.sort(rel, 0)[1] >= tol
    return np.where(ok, rel.argmin(0), -1)


@dataclass
class ShadowZone:
    """Where on a plane the removed object's shadow lies (assumed: what it covers along the
    plane's normal, grown) and how much to brighten it."""

    plane: int
    origin: np.ndarray
    axes: np.ndarray
    cell: float
    zone: np.ndarray  # [h, w] bool texels
    gain: float
    below: float = np.inf  # only what is darker than this (DC colour, 0..1) is in the shadow

    def inside(self, pts: np.ndarray) -> np.ndarray:  # [M, 3] points on the plane -> [M] bool
        i, j, ok = _texel((pts - self.origin) @ self.axes.T / self.cell, *self.zone.shape)
        out = np.zeros(len(pts), bool)
        out[ok] = self.zone[i[ok], j[ok]]
        return out


def shadow_zones(cv2, planes, means: np.ndarray, obj: np.ndarray, kept_on: list[np.ndarray], lum: np.ndarray,
                 lo: np.ndarray, hi: np.ndarray, cell: float, margin_cells: int, split: bool = False,
                 dark_ratio: float | None = None) -> list[ShadowZone]:
    """Per plane, the object's shadow region (the `obj` Gaussians' centres projected along the
    plane's normal, grown by `margin_cells`) and its gain: the median `lum` of the kept Gaussians
    on the plane (`kept_on[k]` [N] bool) in a ring around it over the median inside; planes whose
    region is not darker than its ring (gain < 1.05) or has too few Gaussians to tell are left out.
    `split`: only what inside is darker than the ring's 10th percentile is the shadow (the rest of
    the region is lit), its gain the ring's median over that part's. `dark_ratio` (the shadow from
    the data): the region is instead the connected parts of the plane darker than `dark_ratio` x the
    ring's median (the kept Gaussians' `lum` splatted into the cells, smoothed by one cell) that meet
    the grown cover, within the ring's outer edge; what there is below the ring's median is the
    shadow, its gain the ring's median over that part's; a plane the object is not on one side of
    (more than a tenth of its Gaussians on either side: a desk top at the height of the bed) gets none."""
    zones = []
    for k, (n, off) in enumerate(planes):
        origin, axes, (h, w) = _plane_frame(n, off, lo, hi, cell)
        pts = means[obj]
        pts = pts - (pts @ n + off)[:, None] * n[None]
        i, j, ok = _texel((pts - origin) @ axes.T / cell, h, w)
        cover = np.zeros((h, w), np.uint8)
        cover[i[ok], j[ok]] = 1
        cover = cv2.morphologyEx(cover, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        grow = lambda m, r: cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2))  # noqa: E731
        zone = grow(cover, margin_cells) > 0
        ring = (grow(cover, 4 * margin_cells + 2) > 0) & ~(grow(cover, 2 * margin_cells + 1) > 0)
        sz = ShadowZone(k, origin, axes, cell, zone, 1.0)
        on = kept_on[k]
        pin = sz.inside(means[on])
        sz.zone = ring
        pring = sz.inside(means[on])
        sz.zone = zone
        if pring.sum() < 10:
            continue
        if dark_ratio is not None:
            side = np.sign(means[obj] @ n + off)
            if min((side > 0).mean(), (side < 0).mean()) > 0.1:
                continue  # the object is not on one side of this plane: it cannot cast its shadow on it
            lit = float(np.median(lum[on][pring]))
            gi, gj, g_ok = _texel((means[on] - origin) @ axes.T / cell, h, w)
            acc, cnt = np.zeros((h, w)), np.zeros((h, w))
            np.add.at(acc, (gi[g_ok], gj[g_ok]), lum[on][g_ok])
            np.add.at(cnt, (gi[g_ok], gj[g_ok]), 1.0)
            acc, cnt = cv2.GaussianBlur(acc, (0, 0), 1.0), cv2.GaussianBlur(cnt, (0, 0), 1.0)
            smooth = acc / np.maximum(cnt, 1e-9)
            bound = grow(cover, 4 * margin_cells + 2) > 0
            dark = ((cnt > 0.05) & (smooth < dark_ratio * lit) & bound).astype(np.uint8)
            _, lab = cv2.connectedComponents(dark, connectivity=8)
            meet = np.unique(lab[zone & (dark > 0)])
            sz.zone = np.isin(lab, meet[meet > 0])
            sz.below = lit
            pin = sz.inside(means[on])
            inside = lum[on][pin]
            inside = inside[inside < lit]
            if len(inside) < 10:
                continue
            gain = float(lit / max(np.median(inside), 1e-6))
            if gain >= 1.05:
                sz.gain = min(gain, 3.0)
                zones.append(sz)
            continue
        if pin.sum() < 10:
            continue
        inside = lum[on][pin]
        if split:
            sz.below = float(np.quantile(lum[on][pring], 0.1))
            inside = inside[inside < sz.below]
            if len(inside) < 10:
                continue
        gain = float(np.median(lum[on][pring]) / max(np.median(inside), 1e-6))
        if gain >= 1.05:
            sz.gain = min(gain, 3.0)
            zones.append(sz)
    return zones


@dataclass
class LightShadow:
    """The removed object's shadow under one point light estimated from the data
    (`estimate_light_shadow`): a point is in it where its segment to `light` passes through the
    object's occupancy grid (`origin`, `cell`, `occ` [nx, ny, nz] bool); on plane k it is brightened
    by `gains[k]` (planes without a gain are left as they are)."""

    light: np.ndarray  # [3]
    origin: np.ndarray  # [3]
    cell: float
    occ: np.ndarray  # [nx, ny, nz] bool
    gains: dict
    r2: float = 0.0
    planes: list | None = None
    r2_held: float | None = None  # the same gain on points the search did not see (None: too few)
    others: tuple | None = None  # (origin [3], occ [nx, ny, nz] bool) of the other things near it (`light_others`)

    def gain(self, k: int, pts: np.ndarray) -> np.ndarray:  # [M] the lift of plane k's points in the shadow
        a, c, g = self.gains[k]
        lam = _lambert(self.planes, k, pts, self.light)
        return np.clip((a + c * lam) / np.maximum(a + g * lam, 1e-3), 1.0, 3.0)

    def blocked(self, pts: np.ndarray, chunk: int = 4096) -> np.ndarray:  # [M, 3] -> [M] bool
        """In the object's shadow, and (with `others`) not in another thing's, which stays."""
        b = shadow_blocked(pts, self.light, self.origin, self.cell, self.occ, chunk)
        if b.any():
            b[b] = ~self.others_shadow(pts[b], chunk)
        return b

    def others_shadow(self, pts: np.ndarray, chunk: int = 4096) -> np.ndarray:  # [M, 3] -> [M] bool
        """In the shadow of the other things (`others`; none without them)."""
        if self.others is None:
            return np.zeros(len(pts), bool)
        return shadow_blocked(pts, self.light, self.others[0], self.cell, self.others[1], chunk)


def occupancy(points: np.ndarray, cell: float, grow: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(origin [3], occ [nx, ny, nz] bool): the cells of `cell` holding any of `points` [M, 3],
    closed and grown by `grow` cells (the object's volume from its Gaussians' centres)."""
    from scipy import ndimage

    origin = points.min(0) - (grow + 1) * cell
    idx = np.floor((points - origin) / cell).astype(np.int64)
    shape = idx.max(0) + grow + 2
    occ = np.zeros(shape, bool)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    occ = ndimage.binary_closing(occ, np.ones((3, 3, 3), bool)) | occ
    if grow > 0:
        occ = ndimage.binary_dilation(occ, np.ones((3, 3, 3), bool), iterations=grow)
    return origin, occ


def shadow_blocked(pts: np.ndarray, light: np.ndarray, origin: np.ndarray, cell: float, occ: np.ndarray,
                   chunk: int = 4096, group: int = 128) -> np.ndarray:
    """[M] bool: the segment from each of `pts` [M, 3] to `light` [3] passes through an occupied
    cell of `occ` (sampled every half cell inside the grid's box, from one cell off the point).
    The segments are marched in `group`s of like length (each group only as far as its longest):
    the same samples, so the same answer, as one march of them all."""
    pts = np.asarray(pts, np.float64)
    out = np.zeros(len(pts), bool)
    shape = np.array(occ.shape)
    lo, hi = origin, origin + shape * cell
    flat_occ = occ.ravel()
    strides = np.array([occ.shape[1] * occ.shape[2], occ.shape[2], 1], np.int64)
    for a in range(0, len(pts), chunk):
        p = pts[a:a + chunk]
        d = light[None] - p
        length = np.linalg.norm(d, axis=1)
        d = d / np.maximum(length, 1e-12)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo[None] - p) / d, (hi[None] - p) / d
        t_in = np.nanmax(np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2)), 1)
        t_out = np.nanmin(np.where(np.isnan(t1), np.inf, np.maximum(t1, t2)), 1)
        t_in, t_out = np.maximum(t_in, cell), np.minimum(t_out, length)
        live = np.flatnonzero(t_out > t_in)
        if not len(live):
            continue
        live = live[np.argsort(t_out[live] - t_in[live], kind="stable")]
        for g in range(0, len(live), group):
            r = live[g:g + group]
            steps = int(np.ceil(float((t_out[r] - t_in[r]).max()) / (0.5 * cell))) + 1
            s = t_in[r, None] + 0.5 * cell * np.arange(steps)[None]  # [L, S]
            q = p[r, None] + s[..., None] * d[r, None]
            ijk = np.floor((q - origin) / cell).astype(np.int64)
            ok = (s <= t_out[r, None]) & np.all((ijk >= 0) & (ijk < shape), -1)
            out[r + a] = (flat_occ[np.where(ok, ijk @ strides, 0)] & ok).any(1)
    return out


def _facing(planes, viewer: np.ndarray) -> list:  # each plane (n, d) with n towards `viewer`
    return [(n, off) if float(viewer @ n + off) >= 0 else (-n, -off) for n, off in planes]


def _on_each(mask: np.ndarray, dist: np.ndarray, tol: float) -> list[np.ndarray]:
    """Per plane k, the Gaussians of `mask` within `tol` of it and nearest to it (`dist` [P, N])."""
    nearest = dist.argmin(0)
    return [mask & (dist[k] < tol) & (nearest == k) for k in range(len(dist))]


def _lambert(planes, k: int, pts: np.ndarray, light: np.ndarray) -> np.ndarray:  # [M]: cos to the light
    d = light[None] - pts
    return np.maximum(d @ planes[k][0], 0.0) / np.maximum(np.linalg.norm(d, axis=1), 1e-9)


def _search_light(scores: Callable[[list], list], box_lo: np.ndarray, box_hi: np.ndarray):
    """(the best light position, its score) over the box `box_lo`..`box_hi`: a coarse 6 x 6 x 6 grid,
    then three finer 3 x 3 x 3 ones around the best (each step 2.5 times finer); `scores` maps a list
    of candidates to their scores, and the first candidate above the best so far wins, as a loop
    finds it. (None, -1) when no candidate scores above -1."""
    def first_best(cands, best, best_s):
        for c, sc in zip(cands, scores(cands)):
            if sc > best_s:
                best, best_s = c, sc
        return best, best_s

    step = (box_hi - box_lo) / 5.0
    best, best_s = first_best([box_lo + step * np.array([i, j, k]) for i in range(6) for j in range(6)
                               for k in range(6)], None, -1.0)
    for _ in range(3):
        if best is None:
            return None, best_s
        step = step / 2.5
        centre = best
        best, best_s = first_best([np.clip(centre + step * np.array([i, j, k]), box_lo, box_hi)
                                   for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], best, best_s)
    return best, best_s


def estimate_light_shadow(planes, means: np.ndarray, obj: np.ndarray, on_plane: list[np.ndarray], lum: np.ndarray,
                          box_lo: np.ndarray, box_hi: np.ndarray, cell: float, min_gain: float = 1.1,
                          min_r2: float = 0.02, samples: int = 3000,
                          rng: np.random.Generator | None = None, local: np.ndarray | None = None,
                          viewer: np.ndarray | None = None, check: bool = False,
                          notes: dict | None = None, occluders: np.ndarray | None = None) -> LightShadow | None:
    """The one point light whose shading and shadow of the object (`obj` [N] bool, its Gaussians'
    centres in an occupancy grid of `cell`) best explain the brightness `lum` of the kept Gaussians
    on the planes near it (`on_plane[k] & local` [N] bool): on each plane
    lum = a + c cos(to the light) where lit, a + g cos where shadowed (Lambert with an ambient term,
    least squares per plane); the light position is searched over the box `box_lo`..`box_hi` (a
    coarse grid, then three finer ones around the best) for the largest gain in explained variance
    over the same model without the shadow. A plane point in the object's shadow (near it: `local`)
    is then brightened by (a + c cos) / (a + g cos) (`LightShadow.gain`); planes whose gain is below
    `min_gain` at the median shadowed point get none. None when the shadow explains less than
    `min_r2` of the variance or no plane is darker in it. `viewer` (a point the views see the planes
    from): a light behind a plane cannot light it, and the object casts no shadow on a plane the
    light is nearer to than the object is. `check`: None as well when the light's cross-validated
    gain (`LightShadow.r2_held`) is below `min_r2` or cannot be measured (fewer than 100 points).
    `notes` (a dict): gets the light the search found, its gain and cross-validated gain, even when
    it is refused. `occluders` ([N] bool, other things near it): their shadow counts as shadowed in
    the search and in the planes' fit too (`light_search_others`); the gain still lifts only the
    object's shadow."""
    rng = rng or np.random.default_rng(0)
    if viewer is not None:  # each plane's normal towards the side the views see it from (a light lights that side)
        planes = _facing(planes, viewer)
    origin, occ = occupancy(means[obj], cell, grow=0)
    e_cell = 2.0 * cell  # the search on a coarser grid
    e_origin, e_occ = occupancy(means[obj], e_cell, grow=0)
    e_others = occupancy(means[occluders], e_cell, grow=0) if occluders is not None and occluders.any() else None
    masks = [m & local for m in on_plane] if local is not None else list(on_plane)
    idx = np.concatenate([np.flatnonzero(m) for m in masks]) if masks else np.zeros(0, np.int64)
    which = np.concatenate([np.full(int(m.sum()), k) for k, m in enumerate(masks)]) if masks else idx
    if len(idx) < 50:
        return None
    pick = rng.choice(len(idx), size=min(samples, len(idx)), replace=False)
    # a light nearer a plane than the object is cannot cast the object's shadow on that plane
    reach = {int(k): float(np.max(means[obj] @ planes[int(k)][0] + planes[int(k)][1])) for k in np.unique(which)}

    def beyond(light):  # the planes the light is nearer than the object: no shadow of it there
        return [k for k, r in reach.items() if float(light @ planes[k][0] + planes[k][1]) <= r]

    def sample(sel):  # (points, brightness, plane, total variance about each plane's mean)
        pts, ys, ks = means[idx[sel]], lum[idx[sel]], which[sel]
        return pts, ys, ks, sum(float(((ys[ks == k] - ys[ks == k].mean()) ** 2).sum()) for k in np.unique(ks))

    def fit(light, b, smp):
        pts, ys, ks, sst = smp
        ssr, coef = 0.0, {}
        for k in np.unique(ks):
            m = ks == k
            lam = _lambert(planes, int(k), pts[m], light)
            X = np.stack([np.ones(m.sum()), lam * ~b[m], lam * b[m]], 1) if b is not None else \
                np.stack([np.ones(m.sum()), lam], 1)
            sol, *_ = np.linalg.lstsq(X, ys[m], rcond=None)
            ssr += float(((X @ sol - ys[m]) ** 2).sum())
            coef[int(k)] = sol
        return 1.0 - ssr / sst, coef

    def in_shadow(light, smp):
        b = shadow_blocked(smp[0], light, e_origin, e_cell, e_occ)
        if e_others is not None:  # another thing's shadow is a shadow too
            rest = np.flatnonzero(~b)
            b[rest] = shadow_blocked(smp[0][rest], light, e_others[0], e_cell, e_others[1])
        for k in beyond(light):
            b[smp[2] == k] = False
        return b

    def score(light, smp):
        if viewer is not None and any(float(light @ n + off) <= 0 for n, off in planes):
            return -1.0  # behind a plane the views see: it cannot light it
        b = in_shadow(light, smp)
        if b.sum() < 20 or b.sum() > len(b) - 20:
            return -1.0
        return fit(light, b, smp)[0] - fit(light, None, smp)[0]

    box_lo, box_hi = np.asarray(box_lo, np.float64), np.asarray(box_hi, np.float64)

    workers = min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))

    def search(smp):  # (the best light, its gain)
        def scores(cands):
            with ThreadPoolExecutor(max_workers=workers) as pool:  # numpy's marches release the GIL
                return list(pool.map(lambda c: score(c, smp), cands))
        return _search_light(scores, box_lo, box_hi)

    main = sample(pick)
    if main[3] <= 0:
        return None
    best, best_s = search(main)
    if best is None or best_s < min_r2:
        return None
    _, coef = fit(best, in_shadow(best, main), main)
    # `check` (`LightShadow.r2_held`): two-fold cross-validation of the search: the points split in
    # two halves, the light searched on each and its gain measured on the other; the lesser gain
    r2_held = None
    perm = rng.permutation(len(idx))
    half = min(samples, len(idx) // 2)
    if check and half >= 50:
        folds = [sample(perm[:half]), sample(perm[half:2 * half])]
        gains = []
        for f, other in ((0, 1), (1, 0)):
            lf, _ = search(folds[f])
            o = folds[other]
            b = in_shadow(lf, o) if lf is not None else None
            if lf is None or o[3] <= 0 or not 0 < b.sum() < len(b):
                gains.append(0.0)
            else:
                gains.append(fit(lf, b, o)[0] - fit(lf, None, o)[0])
        r2_held = float(min(gains))
    if notes is not None:
        notes.update(light=best, r2=best_s, r2_held=r2_held)
    if check and (r2_held is None or r2_held < min_r2):
        if notes is not None:
            notes["refused"] = True
        return None
    ls = LightShadow(best, origin, cell, occ, {}, best_s, planes, r2_held)
    for k, (a, c, g) in coef.items():
        mine = idx[which == k]
        if local is not None:
            mine = mine[local[mine]]
        sh = mine[ls.blocked(means[mine])] if len(mine) else mine
        if len(sh) < 10 or not c > g or k in beyond(best):
            continue
        ls.gains[k] = (float(a), float(c), float(g))
        if float(np.median(ls.gain(k, means[sh]))) < min_gain:
            del ls.gains[k]
    return ls if ls.gains else None


@dataclass
class LambertLight:
    """A point light at `light` [3] estimated from the planes' brightness (`estimate_light_lambert`):
    plane k's brightness is about a + c cos(to the light), `shape[k]` = (a, c) scaled so a + c = 1
    (its brightness where the light falls square on it), its normal the one towards the views
    (`normals[k]`); a plane the light does not explain (c = 0) has no shape. `gain`: the held-out
    explained fraction."""

    light: np.ndarray
    shape: dict
    normals: dict
    gain: float

    def shading(self, k: int, pts: np.ndarray) -> np.ndarray | None:  # [M]: plane k's relative shading there
        if k not in self.shape:
            return None
        a, c = self.shape[k]
        return a + c * _lambert([(self.normals[k], 0.0)], 0, pts, self.light)


def estimate_light_lambert(planes, means: np.ndarray, on_plane: list[np.ndarray], lum: np.ndarray,
                           box_lo: np.ndarray, box_hi: np.ndarray, viewer: np.ndarray, min_gain: float = 0.05,
                           samples: int = 4000, cap: float = 0.2, rng: np.random.Generator | None = None,
                           notes: dict | None = None, light: np.ndarray | None = None) -> LambertLight | None:
    """One point light whose Lambert shading best explains the brightness `lum` [N] of the Gaussians
    on each plane (`on_plane[k]` [N] bool), or None. On each plane lum = a + c cos(to the light)
    (ambient plus Lambert; a plane darker towards the light gets its median, c = 0), fitted
    robustly: two rounds of least squares on the points within `cap` times the plane's median
    brightness of the fit, the score the explained fraction of the residuals capped there (a
    shadow, a dark plank, another thing on the plane costs the same however dark: the table's
    shadow under the light does not pull the light away). The light is searched over the box
    `box_lo`..`box_hi` (a coarse grid, then three finer ones around the best); no shadow is
    modelled (`estimate_light_shadow` does that, near one object). None when the light, searched
    on one half of the points, explains less than `min_gain` of the other half's (capped)
    variance, either way round, or with fewer than 200 points. `viewer`: each plane's normal is
    taken towards it (a light lights the side the views see), and a light behind a plane is not
    tried. `notes` (a dict) gets the light and its held-out gain even when it is refused. `light`
    given (found on other planes: `scene_light`): no search and no check, only each plane's a : c
    fitted with it (the gain reads nan)."""
    rng = rng or np.random.default_rng(0)
    planes = _facing(planes, viewer)
    idx = np.concatenate([np.flatnonzero(m) for m in on_plane]) if on_plane else np.zeros(0, np.int64)
    which = np.concatenate([np.full(int(m.sum()), k) for k, m in enumerate(on_plane)]) if on_plane else idx
    if len(idx) < 200:
        return None
    pick = rng.choice(len(idx), size=min(samples, len(idx)), replace=False)
    pts, ys, ks = means[idx[pick]], lum[idx[pick]], which[pick]

    def fit(light, sel):  # (capped explained fraction, {plane: (a, c)}) on the points `sel`
        ssr, sst, coef = 0.0, 0.0, {}
        for k in np.unique(ks[sel]):
            m = sel & (ks == k)
            if m.sum() < 10:
                continue
            y = ys[m]
            X = np.stack([np.ones(m.sum()), _lambert(planes, int(k), pts[m], light)], 1)
            tau = cap * float(np.median(y))
            sol = np.array([float(np.median(y)), 0.0])
            for rnd in range(2):  # least squares on every point, then on those near the first fit
                near = np.abs(X @ sol - y) < tau if rnd else np.ones(len(y), bool)
                if near.sum() < 10:
                    break
                sol = np.linalg.lstsq(X[near], y[near], rcond=None)[0]
                if sol[1] < 0:
                    sol = np.array([float(np.median(y)), 0.0])
            ssr += float(np.minimum((X @ sol - y) ** 2, tau ** 2).sum())
            sst += float(np.minimum((y - np.median(y)) ** 2, tau ** 2).sum())
            coef[int(k)] = (float(sol[0]), float(sol[1]))
        return (1.0 - ssr / sst if sst > 0 else -1.0), coef

    def score(light, sel):
        if any(float(light @ n + off) <= 0 for n, off in planes):
            return -1.0
        return fit(light, sel)[0]

    def search(sel):  # the best light (`_search_light`, one thread: each fit is a few small lstsq)
        return _search_light(lambda cands: [score(c, sel) for c in cands], box_lo, box_hi)[0]

    box_lo, box_hi = np.asarray(box_lo, np.float64), np.asarray(box_hi, np.float64)
    every = np.ones(len(ys), bool)
    if light is not None:
        best, gain = np.asarray(light, np.float64), float("nan")  # a plane it is behind fits c = 0: no shape
    else:
        best = search(every)
        if best is None:
            return None
        half = rng.random(len(ys)) < 0.5
        gains = []
        for a, b in ((half, ~half), (~half, half)):
            la = search(a)
            gains.append(fit(la, b)[0] if la is not None else 0.0)
        gain = float(min(gains))
        if notes is not None:
            notes.update(light=best, gain=gain)
        if gain < min_gain:
            return None
    _, coef = fit(best, every)
    shape = {k: (a / (a + c), c / (a + c)) for k, (a, c) in coef.items() if c > 0 and a + c > 0}
    return LambertLight(best, shape, {k: planes[k][0] for k in shape}, gain)


def shared_lambert_shape(planes, means: np.ndarray, on_plane: list[np.ndarray], lum: np.ndarray, light: np.ndarray,
                         viewer: np.ndarray, samples: int = 1500, cap: float = 0.2,
                         rng: np.random.Generator | None = None) -> tuple[float, float] | None:
    """(a, c), a + c = 1: the one ambient + Lambert shape a + c cos(to `light`) that best explains the
    brightness `lum` of the Gaussians on every plane (`on_plane[k]`), each plane with its own scale
    (its colour), fitted robustly as in `estimate_light_lambert` (two rounds of least squares for
    each plane's scale on the points within `cap` of its median, the residuals capped there); the
    ratio a / c is searched over 0.05..20 (log-spaced). None with no plane of 10 points the light
    falls on."""
    rng = rng or np.random.default_rng(0)
    planes = _facing(planes, viewer)
    data = []
    for k, m in enumerate(on_plane):
        idx = np.flatnonzero(m)
        if len(idx) > samples:
            idx = rng.choice(idx, size=samples, replace=False)
        cos = _lambert(planes, k, means[idx], light)
        if len(idx) >= 10 and (cos > 0).any():
            data.append((lum[idx], cos))
    if not data:
        return None
    best_r, best_ssr = None, np.inf
    for r in np.geomspace(0.05, 20.0, 121):
        ssr = 0.0
        for y, cos in data:
            x = r + cos
            tau = cap * float(np.median(y))
            s = float(np.median(y / x))
            for rnd in range(2):
                near = np.abs(s * x - y) < tau
                if near.sum() < 10:
                    break
                s = float(x[near] @ y[near]) / float(x[near] @ x[near])
            ssr += float(np.minimum((s * x - y) ** 2, tau ** 2).sum())
        if ssr < best_ssr:
            best_r, best_ssr = float(r), ssr
    return best_r / (1.0 + best_r), 1.0 / (1.0 + best_r)


def _log_light(log: Callable[[str], None], notes: dict, what: str, used: bool) -> None:
    """The shading light's line in the removal's log: where `estimate_light_lambert` put it (its
    `notes`), how much of `what`'s brightness it explains, and whether it was refused."""
    if "light" in notes:
        at = notes["light"]
        log(f"shading light: at ({at[0]:.2f}, {at[1]:.2f}, {at[2]:.2f}), explains {notes['gain']:.3f} of {what}' "
            f"brightness on held-out points" + ("" if used else ": refused"))


def scene_lambert_light(planes, means: np.ndarray, pool: np.ndarray, on_planes: list[np.ndarray],
                        lum: np.ndarray, box: tuple[np.ndarray, np.ndarray], viewer: np.ndarray, tol: float,
                        options: "EditOptions", log: Callable[[str], None] = lambda msg: None) -> LambertLight | None:
    """`scene_light`: the light searched on the scene's large planes (up to `options.scene_planes`
    through the Gaussians of `pool`, each holding `scene_plane_share` of them: the floor, the walls,
    the ceiling), then the object's `planes` (their Gaussians `on_planes`) fitted with it
    (`estimate_light_lambert(light=)`); with `shared_shape` one a : c for every plane the light
    is in front of (`shared_lambert_shape`). None when the scene's planes give no light."""
    rng = lambda: np.random.default_rng(options.seed)  # noqa: E731  (a fresh generator for each step)
    big = fit_planes(means[pool], tol, max(200, int(options.scene_plane_share * pool.sum())),
                     options.scene_planes, rng=rng())
    if not big:
        return None
    on_big = _on_each(pool, np.abs(np.stack([means @ n + d for n, d in big])), tol)
    scene = estimate_light_lambert(big, means, on_big, lum, *box, viewer, options.light_min_gain, rng=rng(),
                                   notes=(notes := {}))
    _log_light(log, notes, f"the scene's {len(big)} planes", scene is not None)
    if scene is None:
        return None
    light = estimate_light_lambert(planes, means, on_planes, lum, *box, viewer, rng=rng(), light=scene.light)
    if light is None:
        return None
    light.gain = scene.gain
    if options.shared_shape and (ac := shared_lambert_shape(big, means, on_big, lum, scene.light, viewer, rng=rng())):
        facing = _facing(planes, viewer)
        lit = [k for k, (n, o) in enumerate(facing) if float(scene.light @ n + o) > 0]
        light.shape = {k: ac for k in lit}
        light.normals = {k: facing[k][0] for k in lit}
        log(f"shading light: one shape for every plane, a {ac[0]:.3f} + c {ac[1]:.3f} cos")
    return light


def _light_deshadow_view(cam: Camera, img: np.ndarray, depth: np.ndarray, alpha: np.ndarray, planes,
                         ls: LightShadow, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """`img` with its pixels on a plane with a gain, inside the box lo..hi and in the light's shadow of
    the object, brightened by that plane's gain."""
    unbounded = plane_depths(cam, planes, np.full(3, -np.inf), np.full(3, np.inf))
    on = _plane_pixels(unbounded, depth, alpha, 0.04, 0.5, np.ones(depth.shape, bool))
    out = img.astype(np.float64)
    o, d = _rays(cam)
    for k in ls.gains:
        mine = on == k
        if not mine.any():
            continue
        pts = o + unbounded[k][mine][:, None] * d[mine]
        ys, xs = np.nonzero(mine)
        inb = np.all((pts >= lo) & (pts <= hi), 1)
        hit = np.zeros(len(pts), bool)
        hit[inb] = ls.blocked(pts[inb])
        out[ys[hit], xs[hit]] *= ls.gain(k, pts[hit])[:, None]
    return (np.clip(out, 0, 255) + 0.5).astype(np.uint8)


def _deshadow_view(cam: Camera, img: np.ndarray, depth: np.ndarray, alpha: np.ndarray, planes,
                   zones: list[ShadowZone]) -> np.ndarray:
    """`img` with its pixels on a plane inside that plane's shadow zone brightened by its gain."""
    unbounded = plane_depths(cam, planes, np.full(3, -np.inf), np.full(3, np.inf))
    on = _plane_pixels(unbounded, depth, alpha, 0.04, 0.5, np.ones(depth.shape, bool))
    out = img.astype(np.float64)
    o, d = _rays(cam)
    for z in zones:
        mine = on == z.plane
        if not mine.any():
            continue
        pts = o + unbounded[z.plane][mine][:, None] * d[mine]
        ys, xs = np.nonzero(mine)
        hit = z.inside(pts) & (img[ys, xs].mean(-1) < 255.0 * z.below)
        out[ys[hit], xs[hit]] *= z.gain
    return (np.clip(out, 0, 255) + 0.5).astype(np.uint8)


@dataclass
class Stripes:
    """A plane texture's stripes: `normal` [2] the unit direction across them in texel (u, v)
    coordinates, `profile` [R] the relative brightness of each row of `row` texels from `start`
    (texels along `normal`) on (0 where no sample was), `r2` the held-out fraction it explains."""

    normal: np.ndarray
    start: float
    profile: np.ndarray
    r2: float
    row: float = 1.0

    def at(self, uv: np.ndarray) -> np.ndarray:  # [M, 2] texel coordinates -> [M] relative brightness
        row = np.floor((uv @ self.normal - self.start) / self.row).astype(np.int64)
        ok = (row >= 0) & (row < len(self.profile))
        return np.where(ok, self.profile[np.clip(row, 0, len(self.profile) - 1)], 0.0)


def stripe_profile(uv: np.ndarray, rel: np.ndarray, across: np.ndarray, along: np.ndarray, row: float = 1.0,
                   prior: float = 5.0) -> tuple[float, float, np.ndarray]:
    """(the lesser held-out explained fraction, start, profile) of the samples `rel` [M] at texel
    coordinates `uv` [M, 2] binned in rows of `row` texels across the unit direction `across`:
    each row's mean, shrunk towards 0 by `prior` samples; the rows of the samples on one side of
    their median along `along` predict the other side's, both ways."""
    t = uv @ across
    start = float(np.floor(t.min()))
    idx = np.floor((t - start) / row).astype(np.int64)
    n_rows = int(idx.max()) + 1
    pos = uv @ along
    half = pos >= np.median(pos)
    held = []
    for fit_on in (half, ~half):
        if fit_on.all() or not fit_on.any():  # every sample at one spot along it: nothing held out
            held.append(0.0)
            continue
        cnt = np.bincount(idx[fit_on], minlength=n_rows)
        prof = np.bincount(idx[fit_on], rel[fit_on], minlength=n_rows) / (cnt + prior)
        y = rel[~fit_on]
        sst = float(((y - y.mean()) ** 2).sum())
        held.append(1.0 - float(((y - prof[idx[~fit_on]]) ** 2).sum()) / sst if sst > 0 else 0.0)
    cnt = np.bincount(idx, minlength=n_rows)
    return min(held), start, np.bincount(idx, rel, minlength=n_rows) / (cnt + prior)


def plane_stripes(uv: np.ndarray, rel: np.ndarray, min_r2: float = 0.1, directions: int = 64,
                  prior: float = 5.0, row: float = 1.0) -> Stripes | None:
    """The stripes of a plane texture from its samples at texel coordinates `uv` [M, 2] with
    shading-relative brightness `rel` [M] (0: the shading), or None: for each of `directions`
    directions over 180 degrees the samples are binned in rows of one texel across it and each
    row's mean (shrunk towards 0 by `prior` samples) predicts the samples of that row; the rows of
    the half of the samples on one side along the direction predict the other half's, and the
    direction whose lesser held-out explained fraction is largest is kept if it is at least
    `min_r2` (a texture constant along its stripes: planks, bands; on a texture without them no
    row predicts the other half); the best direction is then refined in sixteenths of the step."""
    uv, rel = np.asarray(uv, np.float64), np.asarray(rel, np.float64)
    if len(rel) < 200 or not np.isfinite(rel).all():
        return None
    best = None
    step = np.pi / directions

    def tried(a: float):  # (the lesser held-out fraction, across, start, the rows' profile, a) along angle a
        along, across = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        r2, start, prof = stripe_profile(uv, rel, across, along, row, prior)
        return r2, across, start, prof, a

    # the coarse directions, then finer ones around the best (long stripes need the angle to a
    # degree or two: a row drifting across a plank over its length averages it with its neighbours)
    for a in np.arange(directions) * step:
        got = tried(float(a))
        if best is None or got[0] > best[0]:
            best = got
    for a in best[4] + np.arange(-8, 9) * step / 16:
        got = tried(float(a))
        if got[0] > best[0]:
            best = got
    if best is None or best[0] < min_r2:
        return None
    return Stripes(best[1], best[2], best[3], best[0], row)


def _recolour_from_plane_textures(cv2, planes, cameras, images, targets, plane_views, lo, hi,
                                  options: EditOptions, counts: dict | None = None,
                                  log: Callable[[str], None] = lambda msg: None,
                                  light: "LightShadow | None" = None,
                                  shade_light: "LambertLight | None" = None) -> int:
    """Recolour, in place, the hole pixels of `targets` on each surface plane from one texture of
    that plane: the training views' seen pixels of the plane (outside the object's footprint)
    back-projected into its 2D coordinates and averaged, the texels no view saw filled along the
    texture's dominant offsets (`dominant_offsets`, `offset_fill`); a pixel whose texel neither a
    view saw nor an offset reached keeps its per-view inpainting.
    With `lattice`, a plane whose texture repeats on a lattice gives its unseen hole pixels the
    lattice's motif at their phase instead (`fit_lattice`; `counts["lattice_planes"]`).
    `light` (with `LightShadow.others`): an unseen hole pixel in another thing's shadow gets the
    plane's shading darkened by that shadow.
    `shade_light` (`shading_light`): a plane it has a shading shape for gets that shape (ambient +
    Lambert across the whole scene) times a colour fitted to the seen texels (`robust_shading`'s
    `basis`), not a polynomial.
    Returns how many texels were filled by offsets."""
    fx = float(np.median([float(c.K[0, 0]) for c in cameras]))
    filled_by_offsets = 0
    for k, (n, off) in enumerate(planes):
        zs = np.concatenate([pv["z"][pv["hole"] & (pv["surface"] == k)] for pv in plane_views])
        if len(zs) == 0:
            continue
        cell = 0.75 * float(np.median(zs)) / fx  # under a training pixel where the hole is
        origin, axes, (h, w) = _plane_frame(n, off, lo, hi, cell)
        acc, wsum, need = np.zeros((h * w, 3)), np.zeros(h * w), np.zeros(h * w, bool)
        spots, colours = [], []  # every sample at its exact texel coordinates (sharp_texture)

        def texels(cam, mask, depth):
            o, d = _rays(cam)
            uv = (o + depth[mask][:, None] * d[mask] - origin) @ axes.T / cell
            i, j, ok = _texel(uv, h, w)
            return i * w + j, ok, uv

        for pv in plane_views:
            cam = cameras[pv["view"]]
            seen = pv["known"] == k
            if seen.any():
                flat, ok, uv = texels(cam, seen, pv["unbounded"][k])
                np.add.at(acc, flat[ok], targets[pv["view"]][seen][ok].astype(np.float64))
                np.add.at(wsum, flat[ok], 1.0)
                if options.sharp_texture or options.lattice:
                    spots.append(uv[ok])
                    colours.append(targets[pv["view"]][seen][ok].astype(np.float64))
            mine = pv["hole"] & (pv["surface"] == k)
            if mine.any():
                flat, ok, _ = texels(cam, mine, pv["z"])
                need[flat[ok]] = True
        need = cv2.dilate(need.reshape(h, w).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        if not (wsum > 0).any() or not need.any():
            continue
        # normalised convolution over a texel: the samples of the views are points, a texel none
        # hit between hit ones is seen all the same
        acc = cv2.GaussianBlur(acc.reshape(h, w, 3), (0, 0), 0.8)
        wsum = cv2.GaussianBlur(wsum.reshape(h, w), (0, 0), 0.8)
        known = wsum > 0.25 * float(np.median(wsum[wsum > 0]))
        tex = acc / np.maximum(wsum, 1e-9)[..., None]
        if options.sharp_texture and spots:
            tex = sharp_samples(np.concatenate(spots), np.concatenate(colours), known, options.sharp_sigma, tex)
        seen8 = (np.clip(tex, 0, 255) + 0.5).astype(np.uint8)  # what the views saw of the plane
        basis = None
        if shade_light is not None and k in shade_light.shape:  # the plane's shading shape at each texel
            ti, tj = np.mgrid[0:h, 0:w].astype(np.float64)
            pts = origin[None] + cell * (tj.reshape(-1, 1) * axes[0][None] + ti.reshape(-1, 1) * axes[1][None])
            basis = shade_light.shading(k, pts).reshape(h, w)
        shade = robust_shading(tex, known, rng=np.random.default_rng(options.seed), degree=options.shading_degree,
                               clip=options.shading_clip, luminance=options.shading_lum, low=options.shading_low,
                               high=options.shading_high, basis=basis) if options.shading_fit else None
        # the seen texture's shading: what the offsets copy is finer than it, the motif modulates it
        low = (_masked_blur(cv2, tex, known, options.offset_detail if options.offset_detail > 0 else 3.0)
               if options.offset_detail > 0 or (options.lattice and spots) else None)
        lat = _plane_lattice(tex, known, low, spots, colours, options, k, log) if options.lattice and spots else None
        if lat is not None and counts is not None:
            counts["lattice_planes"] = counts.get("lattice_planes", 0) + 1
        stripes = None
        if options.stripes and shade is not None and spots:
            suv = np.concatenate(spots)
            smooth = low if low is not None else _masked_blur(cv2, tex, known, 3.0)
            rel = rel0 = np.where(known, (smooth / np.maximum(shade, 1.0)).mean(-1) - 1.0, 0.0)
            if options.stripes_sigma > 0:  # what varies slower than the stripes (shadows, shading) is not theirs
                rel = rel - _masked_blur(cv2, rel, known, options.stripes_sigma)
            stripes = plane_stripes(suv, _bilinear(rel, suv), options.stripes_min_r2)
            if options.stripes_row > 0:
                # the rows again from each sample's own shading-relative brightness at its exact spot on
                # the plane, in rows of `stripes_row` texels (a plank's seam is about a texel wide: the
                # blurred texture's rows lose it); where both find stripes, the one that predicts the
                # held-out samples' own brightness better is kept
                col = np.concatenate(colours)
                rs = col.mean(1) / np.maximum(_bilinear(shade, suv).mean(1), 1.0) - 1.0
                if options.stripes_sigma > 0:
                    rs = rs - _bilinear(_masked_blur(cv2, rel0, known, options.stripes_sigma), suv)
                fine = plane_stripes(suv, rs, options.stripes_fine_min_r2, row=options.stripes_row)
                if fine is not None and stripes is not None:
                    along = np.array([stripes.normal[1], -stripes.normal[0]])
                    if stripe_profile(suv, rs, stripes.normal, along, 1.0)[0] >= fine.r2:
                        fine = None
                if fine is not None:
                    stripes = fine
                    if counts is not None:
                        counts["fine_stripe_planes"] = counts.get("fine_stripe_planes", 0) + 1
            if stripes is not None:
                log(f"stripes: plane {k}: across ({stripes.normal[0]:+.2f}, {stripes.normal[1]:+.2f}), "
                    f"{len(stripes.profile)} rows of {stripes.row:g} texel, held-out fit {stripes.r2:.3f}")
                if counts is not None:
                    counts["stripe_planes"] = counts.get("stripe_planes", 0) + 1
        # seen on a lattice plane: the shading without its (blurred) detail, times the motif
        low_seen = low.astype(np.float32) if lat is not None and options.lattice_seen else None
        if options.offset_detail > 0:  # only what is finer than offset_detail texels is copied
            tex = np.where(known[..., None], tex - low, 0.0)
        offsets = dominant_offsets(tex, known, options.offset_count)
        tex, avail = offset_fill(tex, known, need, offsets)
        filled_by_offsets += int((avail & need & ~known).sum())
        if options.offset_detail > 0:  # a detail to add to the per-view fill, none where no offset reached
            tex = np.where(avail[..., None], tex, 0.0).astype(np.float32)
        else:  # texels neither seen nor reached by an offset keep the per-view inpainting
            tex = (np.clip(tex, 0, 255) + 0.5).astype(np.uint8)
        for pv in plane_views:
            mine = pv["hole"] & (pv["surface"] == k)
            if not mine.any():
                continue
            _, ok, uv = texels(cameras[pv["view"]], mine, pv["z"])
            look = cv2.remap(tex, uv[:, 0].astype(np.float32)[:, None], uv[:, 1].astype(np.float32)[:, None],
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0]
            ys, xs = np.nonzero(mine)
            i, j = np.round(uv[:, 1]).astype(np.int64), np.round(uv[:, 0]).astype(np.int64)
            i, j = np.clip(i, 0, h - 1), np.clip(j, 0, w - 1)
            was_seen = ok & known[i, j]
            in_tex = ok.copy()
            periodic = ok & ~was_seen if lat is not None else np.zeros_like(ok)
            ok &= avail[i, j]
            if stripes is not None and not options.stripes_detail:  # unseen on stripes: their tone alone
                ok &= was_seen
            if shade is not None:  # unseen: the plane's shading continued, not the per-view inpainting's edge
                base_all = cv2.remap(shade, uv[:, 0].astype(np.float32)[:, None], uv[:, 1].astype(np.float32)[:, None],
                                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0]
                unseen = in_tex & ~was_seen
                if stripes is not None:  # and its stripe's tone
                    base_all = base_all * (1.0 + stripes.at(uv))[:, None]
                if light is not None and light.others is not None and k in light.gains and unseen.any():
                    # and another thing's shadow, which the removal leaves where it was
                    o, d = _rays(cameras[pv["view"]])
                    pts = o + pv["z"][mine][unseen][:, None] * d[mine][unseen]
                    dark = light.others_shadow(pts)
                    if dark.any():
                        base_all[np.flatnonzero(unseen)[dark]] /= light.gain(k, pts[dark])[:, None]
                targets[pv["view"]][ys[unseen], xs[unseen]] = (np.clip(base_all[unseen], 0, 255) + 0.5).astype(np.uint8)
            if options.offset_detail > 0:  # unseen: the per-view inpainting plus the copied detail
                base = targets[pv["view"]][ys, xs].astype(np.float32)
                look = (np.clip(base + look, 0, 255) + 0.5).astype(np.uint8)
                seen_look = cv2.remap(seen8, uv[:, 0].astype(np.float32)[:, None], uv[:, 1].astype(np.float32)[:, None],
                                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0]
                look = np.where(was_seen[:, None], seen_look, look)  # seen by some view: that colour
            if periodic.any():  # unseen on a lattice: the per-view inpainting times the motif at its phase
                base = targets[pv["view"]][ys[periodic], xs[periodic]].astype(np.float64)
                look[periodic] = (np.clip(base * (1.0 + lat.at(uv[periodic])), 0, 255) + 0.5).astype(np.uint8)
                ok = ok | periodic
            if low_seen is not None and was_seen.any():  # seen: its shading times the motif too
                at = cv2.remap(low_seen, uv[was_seen, 0].astype(np.float32)[:, None],
                               uv[was_seen, 1].astype(np.float32)[:, None], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)[:, 0].astype(np.float64)
                look[was_seen] = (np.clip(at * (1.0 + lat.at(uv[was_seen])), 0, 255) + 0.5).astype(np.uint8)
                ok = ok | was_seen
            targets[pv["view"]][ys[ok], xs[ok]] = look[ok]
    return filled_by_offsets


def robust_shading(tex: np.ndarray, known: np.ndarray, rounds: int = 4, low: float = 0.75, high: float = 1.35,
                   samples: int = 20000, rng: np.random.Generator | None = None, degree: int = 2,
                   clip: bool = False, luminance: bool = False, basis: np.ndarray | None = None) -> np.ndarray:
    """[h, w, C] a quadratic (`degree` 2; 1: linear) in the texel coordinates fitted per channel to
    the `known` texels of `tex` [h, w, C], robustly: after each round the texels darker than `low`
    or brighter than `high` times the fit (a shadow, a highlight, another surface) are left out of
    the next: the plane's shading continued smoothly across a hole whose edge lies in the object's
    shadow. `clip`: each channel held within `low`..`high` times the kept texels' mean (the
    ratios the rounds keep as the plane's own shading, not a shadow or a highlight). `luminance`:
    the polynomial fitted to the channels' mean, the result the kept texels' mean colour scaled
    by it over their mean luminance. `basis` [h, w] (a light's shading shape at each texel,
    `LambertLight.shading`): the fit is a colour times it instead of the polynomial."""
    h, w = known.shape
    ii, jj = np.nonzero(known)
    if len(ii) < 12:
        return np.where(known[..., None], tex, tex[known].mean(0) if known.any() else 0.0)
    rng = rng or np.random.default_rng(0)
    if len(ii) > samples:
        pick = rng.choice(len(ii), size=samples, replace=False)
        ii, jj = ii[pick], jj[pick]
    if degree not in (1, 2):
        raise ValueError(f"robust_shading: degree must be 1 or 2, got {degree}")
    terms = 6 if degree == 2 else 3
    design = lambda i, j: np.stack([np.ones_like(i, dtype=np.float64), i, j, i * i, i * j, j * j][:terms], -1)  # noqa: E731
    u, v = 2.0 * ii / max(h - 1, 1) - 1.0, 2.0 * jj / max(w - 1, 1) - 1.0
    if basis is not None:  # a colour times the shading's shape at the texel
        design = lambda i, j: i[..., None]  # noqa: E731
        u = basis[ii, jj].astype(np.float64)
    X, Y = design(u, v), tex[ii, jj].astype(np.float64)
    lum = Y.mean(1)
    keep = np.ones(len(ii), bool)
    coef = None
    for _ in range(rounds):
        if keep.sum() < 12:
            break
        coef = np.linalg.lstsq(X[keep], Y[keep], rcond=None)[0]
        ratio = lum / np.maximum((X @ coef).mean(1), 1e-6)
        keep = (ratio > low) & (ratio < high)
    gi, gj = np.mgrid[0:h, 0:w].astype(np.float64)
    kept = keep if keep.sum() >= 12 else np.ones_like(keep)
    if luminance:  # one polynomial for the luminance, the kept texels' mean colour for the hue
        coef = coef.mean(1, keepdims=True)
    out = (design(basis.astype(np.float64), None) if basis is not None
           else design(2.0 * gi / max(h - 1, 1) - 1.0, 2.0 * gj / max(w - 1, 1) - 1.0)) @ coef
    if clip:  # within the ratios the rounds take for the plane's own shading, of its kept texels' mean
        level = (Y[kept].mean(1, keepdims=True) if luminance else Y[kept]).mean(0)
        out = np.clip(out, low * level, high * level)
    if luminance:
        colour = Y[kept].mean(0)
        out = out * (colour / max(float(colour.mean()), 1e-6))[None, None, :]
    return out.astype(np.float32)


def _masked_blur(cv2, tex: np.ndarray, known: np.ndarray, sigma: float) -> np.ndarray:
    """`tex` [h, w, C] or [h, w] blurred by `sigma` texels over its `known` texels only
    (normalised convolution)."""
    m = known.astype(np.float64)
    weight = np.maximum(cv2.GaussianBlur(m, (0, 0), sigma), 1e-6)
    if tex.ndim == 2:
        return cv2.GaussianBlur(tex * m, (0, 0), sigma) / weight
    return cv2.GaussianBlur(tex * m[..., None], (0, 0), sigma) / weight[..., None]


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """`img` [h, w, C] or [h, w] at texel coordinates `uv` [M, 2] (column, row), bilinear, clamped
    at the edges: [M, C] or [M]."""
    from scipy.ndimage import map_coordinates

    at = lambda a: map_coordinates(a, [uv[:, 1], uv[:, 0]], order=1, mode="nearest")  # noqa: E731
    return at(img) if img.ndim == 2 else np.stack([at(img[..., c]) for c in range(img.shape[-1])], 1)


def _plane_lattice(tex: np.ndarray, known: np.ndarray, low: np.ndarray, spots: list, colours: list,
                   options: EditOptions, plane: int, log: Callable[[str], None]) -> Lattice | None:
    """The lattice of one plane's texture `tex` [h, w, 3] (float, its `known` texels; `low` its
    shading, `_masked_blur`) with its motif folded from the views' samples (`spots` [M, 2] texel
    coordinates, `colours` [M, 3]), or None where the fold explains less than
    `options.lattice_min_r2` of the detail."""
    uv = np.concatenate(spots)
    col = np.concatenate(colours)
    at = _bilinear(low, uv)
    rel = col / np.maximum(at, 1.0) - 1.0  # [M, 3] relative detail: the motif modulates the shading
    lum = col.mean(1) / np.maximum(at.mean(1), 1.0) - 1.0
    lat = fit_lattice(np.where(known, (tex - low).mean(-1), 0.0), known, uv, lum,
                      rng=np.random.default_rng(options.seed))
    if lat is None:
        log(f"lattice: plane {plane}: none found")
        return None
    log(f"lattice: plane {plane}: periods ({lat.basis[0, 0]:.3f}, {lat.basis[0, 1]:.3f}), "
        f"({lat.basis[1, 0]:.3f}, {lat.basis[1, 1]:.3f}) texels, fold explains {lat.r2:.3f}")
    if lat.r2 < options.lattice_min_r2:
        return None
    lat.motif = _fold(lat.phase(uv), rel, 16)[0]
    return lat


def fill_removed(arrays: dict[str, np.ndarray],  # GEOMETRY + latents of the full scene
                 selection: Selection,
                 cameras: Sequence[Camera], images: np.ndarray,  # [V, H, W, 3] u8 training views
                 background: Tensor | None, options: EditOptions,
                 log: Callable[[str], None] = lambda msg: None,
                 labels: np.ndarray | None = None, object_class: int | None = None) -> FillResult:
    """The scene without the object, its revealed hole inpainted and fine-tuned (module docstring).
    `labels` [N] (the field's class of every Gaussian) and `object_class` (the text's class) guard
    the residue rule: only what the field labels the object or a surface it stood on goes."""
    import cv2
    from scipy.spatial import cKDTree

    import raster
    from gaussians.model import GaussianModel, inverse_sigmoid, knn_initial_scales
    from gaussians.sh import rgb_to_sh, sh_colors
    from gaussians.train import TrainConfig, camera_centers, fit

    sel = selection.selected
    t = {n: torch.as_tensor(np.asarray(a, np.float32)) for n, a in arrays.items()}
    full = Geometry.from_raw(t["means"], t["log_scales"], t["quats"], t["opacity_logits"])
    # Gaussians no training view saw, close to the object: what stood behind and under it, never
    # fitted (the dark residue); they go with it and the hole is refitted.
    means = t["means"].double().numpy()
    lo, hi = means[sel].min(0), means[sel].max(0)
    extent = float((np.percentile(means, 99, 0) - np.percentile(means, 1, 0)).max())
    pad = 0.15 * float((hi - lo).max()) + 0.05 * extent
    # what counts as another object (`other_objects`): `keep_others`' sizes and the object's box
    others_sizes = (options.others_min_size * int(sel.sum()),
                    (np.percentile(means[sel], 2, 0), np.percentile(means[sel], 98, 0)), options.others_outside)
    near = np.all((means >= lo - pad) & (means <= hi + pad), axis=1)
    seen = selection.seen_weight >= options.min_seen_weight
    hidden = near & ~sel & ~seen
    drop = sel | hidden
    counts = {"hidden_dropped": int(hidden.sum())}
    rng = np.random.default_rng(options.seed)
    # the surfaces the object stood on and against: planes through the seen Gaussians around it
    tol = 0.01 * extent
    ring = np.all((means >= lo - 2 * pad) & (means <= hi + 2 * pad), axis=1) & ~drop & seen
    refused: list = []
    centres = np.stack([c.center.double().numpy() for c in cameras]) if cameras else np.zeros((0, 3))

    around = means[ring]

    def surface(n: np.ndarray, d: float) -> bool:  # one of the surfaces the object stood on or against
        return ((not options.one_side_planes or one_sided(means[sel], n, d, tol))
                and (not options.camera_side_planes or camera_side(means[sel], n, d, centres, tol))
                and (not options.opaque_planes or opaque(around, n, d, centres, tol, options.opaque_behind)))

    planes = fit_planes(around, tol=tol, min_inliers=max(20, int(options.plane_min_share * len(around))), rng=rng,
                        max_planes=options.max_planes, accept=surface, rejected=refused)
    counts["planes"] = len(planes)
    dist = np.abs(np.stack([means @ n + d for n, d in planes])) if planes else None  # [P, N], read by every rule below
    if options.bridges_off_surfaces and selection.bridged is not None and selection.bridged.any() and planes:
        # a part reached only through the bridges that lies on a surface (the floor under a table the
        # field called table) is the surface's, not the object's: it stays
        on_surface = bridged_on_surfaces(selection.bridged, dist, tol, options.residue_off)
        if on_surface.any():
            sel = sel & ~on_surface
            drop = sel | hidden
            counts["bridged_on_surfaces_kept"] = int(on_surface.sum())
    if refused:
        counts["planes_through_object"] = len(refused)
        log(f"planes: {len(refused)} left out that cut through the object, lie in front of it or are seen through (" + ", ".join(
            f"n ({n[0]:+.2f}, {n[1]:+.2f}, {n[2]:+.2f}), d {d:+.3f}" for n, d in refused) + ")")
    residue = np.zeros_like(drop)
    rescued = np.zeros_like(drop)  # what `residue_keep_others` left with another object
    cells = _cells(means, sel, options.cell_fraction)
    in_cells = grown_cells(cells, sel, 0)
    if options.residue and options.cluster and planes and labels is not None:
        # what is left in the object's own cells off every surface plane, labelled the object or one
        # of those surfaces, is the object's (a part its masks missed, floaters of the wall it hid):
        # it goes with it; another object standing beside it (a chair at the table) stays
        off_planes = off_surfaces(dist, tol, options.residue_off)
        on = ring & (dist.min(0) < tol)
        surface_classes = {int(np.bincount(labels[on & (dist.argmin(0) == k)]).argmax())
                           for k in range(len(planes)) if (on & (dist.argmin(0) == k)).any()}
        own = surface_classes | ({int(object_class)} if object_class is not None else set())  # its class, its surfaces'
        ok_label = np.isin(labels, sorted(own))
        grown = in_cells if options.residue_grow == 0 else grown_cells(cells, sel, options.residue_grow)
        residue = cell_residue(dist, tol, options.residue_off, grown, drop, ok_label)
        if options.residue_colour > 0 and sel.sum() > 1:
            # and what continues it in place and colour beyond those cells (a bed's foot the features called wall)
            from gaussians.sh import C0

            spacing, _ = cKDTree(means[sel]).query(means[sel], k=2)
            rgb = t["sh"][:, 0].double().numpy() * C0 + 0.5
            may_take = ok_label  # the labels the growth may take
            if options.residue_any_label:  # any but another object's
                may_take = ~other_objects(means, labels, ~drop, own, options.light_cell * extent, *others_sizes)
            by_colour = colour_grown(means, rgb, sel | residue, off_planes & ~drop & may_take & seen,
                                     options.residue_reach * float(np.median(spacing[:, 1])), options.residue_colour,
                                     options.residue_rounds)
            counts["residue_by_colour"] = int(by_colour.sum())
            residue = residue | by_colour
        if options.residue_box:
            # and what is left in its box off every surface, labelled it or one of its surfaces:
            # a part its masks missed beyond its cells (a bed's dark frame along its foot)
            boxed = box_residue(means, lo, hi, drop | residue, off_planes, ok_label)
            counts["residue_box"] = int(boxed.sum())
            residue = residue | boxed
        if options.residue_keep_others and residue.any():
            joined = joined_to_others(means, labels, drop, off_planes, own,
                                      options.residue_join_cell * options.light_cell * extent, *others_sizes)
            rescued = residue & joined
            counts["residue_kept_with_others"] = int(rescued.sum())
            residue = residue & ~joined
        drop = drop | residue
    counts["residue_dropped"] = int(residue.sum())
    keep = ~drop
    zones: list[ShadowZone] = []
    if options.deshadow and planes:
        from gaussians.sh import C0

        kept_on = _on_each(keep & seen, dist, tol)
        dc = t["sh"][:, 0].double().numpy() * C0 + 0.5
        zones = shadow_zones(cv2, planes, means, drop, kept_on, dc.mean(1), lo - 2 * pad, hi + 2 * pad,
                             0.01 * extent, max(1, int(round(options.deshadow_margin / 0.01))), options.deshadow_split,
                             options.shadow_ratio if options.shadow_from_data else None)
        sh_all = t["sh"].clone()
        for z in zones:
            mine = np.flatnonzero(kept_on[z.plane])[z.inside(means[kept_on[z.plane]])]
            mine = mine[dc.mean(1)[mine] < z.below]
            if len(mine):
                m = torch.as_tensor(mine)
                rgb = sh_all[m, 0] * C0 + 0.5
                sh_all[m, 0] = (z.gain * rgb - 0.5) / C0
                sh_all[m, 1:] = sh_all[m, 1:] * z.gain
        t["sh"] = sh_all
        counts["deshadowed_planes"] = len(zones)
    viewer = np.mean([c.center.double().numpy() for c in cameras], 0) if cameras else None  # the side the views see from
    light = None
    if options.light_shadow and planes:
        from gaussians.sh import C0

        blo, bhi = lo - 3 * pad, hi + 3 * pad
        local = np.all((means >= blo) & (means <= bhi), axis=1)
        objm = sel | residue

        # a plane the object reaches through (a desk top at its height) gets no shadow
        whole = [keep & (dist[k] < tol) & (dist.argmin(0) == k) if one_sided(means[objm], *planes[k]) else np.zeros_like(keep)
                 for k in range(len(planes))]
        on_k = [m & local for m in whole]
        dc = t["sh"][:, 0].double().numpy() * C0 + 0.5
        # the other things that shadow the planes near it: kept, seen, opaque Gaussians off every
        # surface plane in the box around it (a chair at the table); their shadow stays
        opac = 1.0 / (1.0 + np.exp(-t["opacity_logits"].double().numpy()))
        others = keep & seen & local & (opac > 0.5) & (dist.min(0) > 2 * tol)
        light = estimate_light_shadow(planes, means, objm, [m & seen for m in whole], dc.mean(1),
                                      np.percentile(means, 2, 0), np.percentile(means, 98, 0),
                                      options.light_cell * extent, rng=np.random.default_rng(options.seed), local=local,
                                      check=options.light_check, notes=(found := {}),
                                      viewer=viewer,
                                      occluders=others if options.light_search_others else None)
        if light is not None and options.light_others and others.any():
            light.others = occupancy(means[others], light.cell, grow=0)
        lifted = 0
        if light is None and found.get("refused"):
            held = "n/a" if found["r2_held"] is None else f"{found['r2_held']:.3f}"
            log(f"light shadow: the light found at ({found['light'][0]:.2f}, {found['light'][1]:.2f}, "
                f"{found['light'][2]:.2f}) explains {found['r2']:.3f} more but {held} on held-out points: refused")
        if light is not None:
            sh_all = t["sh"].clone()
            for k in light.gains:
                cand = np.flatnonzero(on_k[k])
                mine = cand[light.blocked(means[cand])]
                if len(mine):
                    m = torch.as_tensor(mine)
                    gain = torch.as_tensor(light.gain(k, means[mine]), dtype=sh_all.dtype)[:, None]
                    sh_all[m, 0] = (gain * (sh_all[m, 0] * C0 + 0.5) - 0.5) / C0
                    sh_all[m, 1:] = sh_all[m, 1:] * gain[:, None]
                    lifted += len(mine)
            t["sh"] = sh_all
            held = "n/a" if light.r2_held is None else f"{light.r2_held:.3f}"
            log(f"light shadow: light at ({light.light[0]:.2f}, {light.light[1]:.2f}, {light.light[2]:.2f}), split "
                f"explains {light.r2:.3f} more ({held} on held-out points), planes {sorted(light.gains)}")
        counts["light_lifted"] = lifted
    shade_light = None
    if options.shading_fit and options.shading_light and options.plane_offsets and planes and viewer is not None:
        from gaussians.sh import C0

        # the light from the surfaces' brightness over the whole scene (the falloff towards the walls)
        on_planes = _on_each(keep & seen, dist, tol)
        bright = (t["sh"][:, 0].double().numpy() * C0 + 0.5).mean(1)
        box = np.percentile(means, 2, 0), np.percentile(means, 98, 0)
        if options.scene_light:  # a sofa's own floor and one wall place the light poorly
            shade_light = scene_lambert_light(planes, means, keep & seen, on_planes, bright, box, viewer, tol, options, log)
            if shade_light is not None:
                counts["shading_light_scene"] = 1
        if shade_light is None:
            shade_light = estimate_light_lambert(planes, means, on_planes, bright, *box, viewer, options.light_min_gain,
                                                 rng=np.random.default_rng(options.seed), notes=(lam_notes := {}))
            _log_light(log, lam_notes, "the object's planes", shade_light is not None)
        counts["shading_light"] = int(shade_light is not None)
    rest = {n: a[keep] for n, a in t.items()}
    rest_geom = full.subset(torch.as_tensor(keep))
    textures = []
    if options.plane_texture and planes:
        # the surfaces' texture from around the object only (in its cells on a plane may lie what is
        # left of it, pressed against the wall or the floor)
        member = np.all((means >= lo - 2 * pad) & (means <= hi + 2 * pad), axis=1) & keep & seen & ~in_cells
        log_scale = t["log_scales"].double().numpy().mean(1)
        rgb = np.clip(sh_colors(0, t["sh"][:, :1], t["means"], torch.zeros(3)).double().numpy(), 0, 1)
        opac = 1.0 / (1.0 + np.exp(-t["opacity_logits"].double().numpy()))
        textures = [plane_texture(cv2, plane, planes, means, rgb, opac, log_scale, member, tol, lo - pad, hi + pad,
                                  options.texture_cell * extent, options.inpaint_radius) for plane in planes]
    H, W = images.shape[1:3]
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * options.dilate_px + 1,) * 2)
    targets, holes, new_pts, new_rgb, new_plane = [], [], [], [], []
    per_view = max(1, options.max_new // max(len(cameras), 1))
    obj = torch.as_tensor(drop, dtype=torch.float32)[:, None]
    in_cells_rest = torch.as_tensor(in_cells[keep], dtype=torch.float32)[:, None]
    other_rest = None
    if options.keep_others and planes and labels is not None:
        # kept Gaussians the field labels neither the object nor a surface it stood on: another
        # object (a chair pushed under the table), drawn as it is, not painted over as the floor
        on_k = ring & (dist.min(0) < tol)
        surf = {int(np.bincount(labels[on_k & (dist.argmin(0) == k)]).argmax())
                for k in range(len(planes)) if (on_k & (dist.argmin(0) == k)).any()}
        other = other_objects(means, labels, keep, surf | ({int(object_class)} if object_class is not None else set()),
                              options.light_cell * extent, *others_sizes)
        other = other | rescued  # a chair's legs the field called floor: the chair's, drawn as they are
        other_rest = torch.as_tensor(other[keep], dtype=torch.float32)[:, None]
        counts["others_kept"] = int((other & keep & in_cells).sum())
    picks: list[tuple[int, np.ndarray, np.ndarray]] = []  # (view, ys, xs) of the seeds
    plane_views: list[dict] = []  # per view, what the plane textures need (plane_offsets)
    with torch.no_grad():
        for vi, (cam, img) in enumerate(zip(cameras, images)):
            footprint = render_channels(full, obj, cam, torch.zeros(1))[..., 0].numpy() > options.hole_alpha
            footprint = cv2.dilate(footprint.astype(np.uint8), kernel) > 0
            res = raster.render(rest_geom.means, rest_geom.quats, rest_geom.scales, rest_geom.opacities,
                                view_colors(rest["sh"], rest_geom.means, cam.center), cam.viewmat, cam.K,
                                cam.width, cam.height, background)
            alpha, depth = res.alpha.numpy(), res.depth.numpy()
            rgb8 = (res.image.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
            hole = footprint & (alpha < options.cover_alpha)
            if options.repaint_cells:  # drawn there mostly by what is left in the object's cells: repainted
                hole = hole | (footprint & (render_channels(rest_geom, in_cells_rest, cam, torch.zeros(1))[..., 0].numpy() > 0.5))
            if zones:  # the training view with the object's shadow lifted as well
                img = _deshadow_view(cam, img, depth, alpha, planes, zones)
            if light is not None:  # the training view with the light's shadow of the object lifted
                img = _light_deshadow_view(cam, img, depth, alpha, planes, light, blo, bhi)
            target = np.where(footprint[..., None], rgb8, img)
            if hole.any():
                hole8 = hole.astype(np.uint8)
                d_fill = cv2.inpaint(np.where(hole, 0.0, depth).astype(np.float32), hole8, options.inpaint_radius,
                                     cv2.INPAINT_TELEA)
                surface = np.full((H, W), -1, np.int64)
                known_surface = np.full((H, W), -1, np.int64)
                if planes:
                    pd = plane_depths(cam, planes, lo - pad, hi + pad)  # [P, H, W]
                    if options.behind_planes:  # a surface the object hid lies behind it, not in front
                        front = raster.render(full.means, full.quats, full.scales, full.opacities,
                                              view_colors(t["sh"], full.means, cam.center), cam.viewmat, cam.K,
                                              cam.width, cam.height, background).depth.numpy()
                        pd = planes_behind(pd, front, footprint)
                    nearest = pd.argmin(0)
                    z = np.take_along_axis(pd, nearest[None], 0)[0]
                    on = np.isfinite(z)
                    surface[on] = nearest[on]
                    # a footprint pixel the remaining Gaussians draw off the surface that should be
                    # there (a wall Gaussian hanging in front of the floor it hid) is part of the hole
                    # (with `repaint_surface` also one they draw on it, a smear: from its texture too)
                    off = footprint & on
                    if not options.repaint_surface:
                        off &= np.abs(depth - z) > 0.12 * z
                    if other_rest is not None and off.any():
                        off &= render_channels(rest_geom, other_rest, cam, torch.zeros(1))[..., 0].numpy() < options.others_weight
                    if off.any():
                        hole = hole | off
                        hole8 = hole.astype(np.uint8)
                        d_fill = cv2.inpaint(np.where(hole, 0.0, depth).astype(np.float32), hole8,
                                             options.inpaint_radius, cv2.INPAINT_TELEA)
                    d_fill = np.where(hole & on, z, d_fill)
                    unbounded = plane_depths(cam, planes, np.full(3, -np.inf), np.full(3, np.inf))
                    # rendered depth sits a few per cent in front of the surface (blending): a loose match
                    rel = np.abs(unbounded - depth[None]) / np.maximum(depth[None], 1e-3)
                    known_surface = np.where((rel.min(0) < 0.12) & (alpha > 0.5), rel.argmin(0), -1)
                    if options.plane_offsets:
                        plane_views.append({"view": vi, "hole": hole, "surface": surface, "z": z, "footprint": footprint,
                                            "unbounded": unbounded,
                                            "known": _plane_pixels(unbounded, depth, alpha, 0.04, 0.9, ~hole & ~footprint,
                                                                   options.exclusive_samples)})
                target = _inpaint_by_surface(cv2, target, hole, surface, known_surface, options.inpaint_radius,
                                             footprint if options.footprint_sources_off else None)
                if textures:  # a hole pixel on a surface: that surface's one texture, the same in every view
                    o, d = _rays(cam)
                    for k, tex in enumerate(textures):
                        mine = hole & (surface == k)
                        if tex is not None and mine.any():
                            pts = o + z[mine][:, None] * d[mine]
                            target[mine] = tex.lookup(pts)
                # seeds only on a surface found around the object (a depth inpainted across the hole
                # puts them in mid-air, where other views see them outside it)
                seedable = hole & (d_fill > 0) & ((surface >= 0) if planes else True)
                ys, xs = np.nonzero(seedable)
                if len(ys):
                    pick = rng.choice(len(ys), size=min(per_view, len(ys)), replace=False)
                    new_pts.append(_lift(cam, ys[pick].astype(np.float64), xs[pick].astype(np.float64),
                                         d_fill[ys[pick], xs[pick]].astype(np.float64)))
                    picks.append((vi, ys[pick], xs[pick]))
                    new_plane.append(surface[ys[pick], xs[pick]])
            targets.append(target)
            holes.append(hole)
    if options.plane_offsets and plane_views:
        counts["offset_texels"] = _recolour_from_plane_textures(cv2, planes, cameras, images, targets, plane_views,
                                                                 lo - 2 * pad, hi + 2 * pad, options, counts, log,
                                                                 light, shade_light)
    new_rgb = [targets[vi][ys, xs] for vi, ys, xs in picks]
    counts["hole_pixels"] = int(sum(h.sum() for h in holes))
    new_pts_a = np.concatenate(new_pts) if new_pts else np.zeros((0, 3))
    new_rgb_a = np.concatenate(new_rgb) if new_rgb else np.zeros((0, 3), np.uint8)
    new_plane_a = np.concatenate(new_plane) if new_plane else np.zeros(0, np.int64)
    n_new = len(new_pts_a)
    counts["seeded"] = n_new
    # the remaining Gaussians mostly inside the hole are refitted with the new ones
    s = max(1, options.vote_downsample)
    votes = blend_votes(rest_geom, [(_downsampled(c, s), torch.as_tensor(h[::s, ::s]).long())
                                    for c, h in zip(cameras, holes)], 2).numpy()
    in_hole = (votes[:, 1] > 0.5 * votes.sum(1)) & (votes[:, 1] > 0)
    counts["refitted"] = int(in_hole.sum())

    n_rest = int(keep.sum())
    sh = rest["sh"]
    new_latents = rest["latents"][:0]
    train = {n: rest[n][torch.as_tensor(in_hole)] for n in ("means", "log_scales", "quats", "opacity_logits", "sh")}
    if n_new:
        rest_means = rest["means"].double().numpy()
        nn = cKDTree(rest_means).query(new_pts_a, k=1)[1] if n_rest else np.zeros(n_new, np.int64)
        scales = knn_initial_scales(np.concatenate([new_pts_a, rest_means[in_hole]]))[:n_new]
        new_sh = torch.zeros(n_new, sh.shape[1], 3)
        new_sh[:, 0] = rgb_to_sh(torch.as_tensor(new_rgb_a, dtype=torch.float32) / 255.0)
        quats = torch.zeros(n_new, 4)
        quats[:, 0] = 1.0
        log_scales = torch.log(torch.as_tensor(scales, dtype=torch.float32))[:, None].repeat(1, 3)
        if options.flat_seeds:  # a seed on a plane is a disc in it (its local z along the normal), so it
            for k, (n, _) in enumerate(planes):  # draws on the surface, not in front of the one beside it
                on = torch.as_tensor(new_plane_a == k)
                if on.any():
                    quats[on] = torch.as_tensor(_quat_z_to(n), dtype=torch.float32)
                    log_scales[on, 2] = log_scales[on, 2] + math.log(options.flat_ratio)
        grown = {"means": torch.as_tensor(new_pts_a, dtype=torch.float32),
                 "log_scales": log_scales,
                 "quats": quats, "opacity_logits": torch.full((n_new,), inverse_sigmoid(options.new_opacity)),
                 "sh": new_sh}
        train = {n: torch.cat([train[n], grown[n]]) for n in train}
        new_latents = rest["latents"][torch.as_tensor(nn)]
    loss: list[float] = []
    if options.iterations > 0 and len(train["means"]):
        # only the hole's Gaussians are parameters; every other one is drawn, as it is, beside them
        model = GaussianModel.from_arrays(train)
        frozen = full.subset(torch.as_tensor(keep)).subset(torch.as_tensor(~in_hole))
        frozen_sh = rest["sh"][torch.as_tensor(~in_hole)]
        degree = int(round(math.sqrt(sh.shape[1]))) - 1

        def render(means, quats, scales, opacities, colors, viewmat, K, width, height, background=None):
            campos = camera_centers(viewmat[None])[0]
            fc = sh_colors(degree, frozen_sh, frozen.means, campos)
            return raster.render(torch.cat([frozen.means, means]), torch.cat([frozen.quats, quats]),
                                 torch.cat([frozen.scales, scales]), torch.cat([frozen.opacities, opacities]),
                                 torch.cat([fc, colors]), viewmat, K, width, height, background)

        cfg = TrainConfig(iterations=options.iterations, lr_means_init=1.6e-4, lr_means_final=1.6e-5,
                          lr_sh_dc=1e-2, lr_scales=1e-2, sh_increase_frac=1e-9, densify_from_frac=1.0,
                          **({"lr_sh_rest": 0.0} if options.diffuse_fill else {}),
                          densify_until_frac=0.0, opacity_reset_frac=0.0, seed=options.seed)
        viewmats = torch.stack([c.viewmat for c in cameras])
        Ks = torch.stack([c.K for c in cameras])
        imgs = torch.as_tensor(np.stack(targets).astype(np.float32) / 255.0)
        def steps(it):  # the fine-tune's progress, every tenth of it
            every = max(1, options.iterations // 10)
            for i in it:
                if i % every == 0:
                    log(f"fine-tune step {i}/{options.iterations}")
                yield i

        loss = fit(model, imgs, viewmats, Ks, cfg, background=background, render=render, progress=steps).loss
        model.active_sh_degree = model.max_sh_degree
        train = {n: torch.as_tensor(a) for n, a in model.to_arrays().items()}
    # the remaining Gaussians in their order (the refitted ones updated), then the seeded ones
    out = {n: rest[n].clone() for n in ("means", "log_scales", "quats", "opacity_logits", "sh")}
    n_in = int(in_hole.sum())
    for n in out:
        out[n][torch.as_tensor(in_hole)] = train[n][:n_in]
        out[n] = torch.cat([out[n], train[n][n_in:]])
    out["latents"] = torch.cat([rest["latents"], new_latents])
    log(f"filled: {counts['hole_pixels']} hole pixels on {len(planes)} planes, {n_new} Gaussians seeded, "
        f"{counts['refitted']} refitted, {options.iterations} steps")
    return FillResult({n: a.detach().numpy().astype(np.float32) for n, a in out.items()}, counts, loss)


def _quat_z_to(n: np.ndarray) -> np.ndarray:  # [4] wxyz: the rotation taking the z axis to unit n
    n = np.asarray(n, np.float64) / np.linalg.norm(n)
    axis = np.cross([0.0, 0.0, 1.0], n)
    s = np.linalg.norm(axis)
    if s < 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0])  # along z already (a disc is the same flipped)
    angle = math.atan2(s, n[2])
    return np.concatenate([[math.cos(angle / 2)], axis / s * math.sin(angle / 2)])


def _lift(cam: Camera, ys: np.ndarray, xs: np.ndarray, z: np.ndarray) -> np.ndarray:  # [M, 3] world
    o, d = _rays(cam)
    return o + z[:, None] * d[ys.astype(np.int64), xs.astype(np.int64)]


def _downsampled(cam: Camera, s: int) -> Camera:
    """The camera keeping every s-th pixel from 0 (as Camera.from_ingest's `downsample`)."""
    if s <= 1:
        return cam
    K = cam.K.clone()
    K[:2] /= s
    return Camera(cam.viewmat, K, (cam.width + s - 1) // s, (cam.height + s - 1) // s)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB of two u8 images over the pixels of `mask` (all by default); nan for no pixel."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) / 255.0
    if mask is not None:
        d = d[np.asarray(mask, bool)]
    if d.size == 0:
        return float("nan")
    mse = float(np.mean(d ** 2))
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)
