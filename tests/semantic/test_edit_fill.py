"""The fill's texture and shadow helpers (`semantic.edit`): dominant offsets, the offset fill, the
shadow zone's gain. Pure numpy / OpenCV, no scene."""

import numpy as np
import pytest

from semantic.edit import (Lattice, Stripes, dominant_offsets, fit_lattice, fold_r2, offset_fill, plane_stripes,
                           planes_behind, shadow_zones, sharp_samples)


def _wallpaper(h=60, w=80, period=9, seed=0):
    """A dotted lattice of `period` texels with a little noise, as an [h, w, 3] float image."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    dots = ((y % period) < 3) & ((x % period) < 3)
    lum = 200.0 - 120.0 * dots + rng.normal(0, 4, (h, w))
    return np.repeat(lum[..., None], 3, -1)


def test_dominant_offsets_find_the_period_of_a_lattice():
    img = _wallpaper()
    known = np.ones(img.shape[:2], bool)
    known[20:40, 30:50] = False
    offsets = dominant_offsets(img, known, count=4)
    assert len(offsets) == 4
    for dy, dx, score in offsets:  # every one a lattice vector, none the central lobe
        assert dy % 9 == 0 and dx % 9 == 0 and (dy, dx) != (0, 0), offsets
        assert score > 0.5


def test_offset_fill_continues_a_lattice_in_phase_where_a_mean_would_not():
    img = _wallpaper()
    known = np.ones(img.shape[:2], bool)
    known[20:40, 30:50] = False
    hidden = np.where(known[..., None], img, 0.0)
    offsets = dominant_offsets(hidden, known, count=4)
    out, filled = offset_fill(hidden, known, ~known, offsets)
    assert filled[~known].all()
    err = np.abs(out[~known] - img[~known]).mean()
    flat = np.abs(img[known].mean(0) - img[~known]).mean()  # the best single colour
    assert err < 10 and err < 0.3 * flat, (err, flat)


def test_offset_fill_without_offsets_fills_nothing():
    img = _wallpaper()
    known = np.ones(img.shape[:2], bool)
    known[20:40, 30:50] = False
    out, filled = offset_fill(img, known, ~known, [])
    assert not filled[~known].any()
    assert np.array_equal(out, img)


def _floor(dark: float, seed=1):
    """Gaussians on the floor z = 0 of a 4 m room, those under the object (a 1 m box at the
    centre, 0.4-0.8 m high) `dark` times as bright, plus the object's own Gaussians."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-2, 2, (4000, 2)), np.zeros(4000)]
    under = np.all(np.abs(floor[:, :2]) < 0.5, axis=1)
    lum = rng.uniform(0.5, 0.7, 4000) * np.where(under, dark, 1.0)
    obj = np.c_[rng.uniform(-0.5, 0.5, (800, 2)), rng.uniform(0.4, 0.8, 800)]
    means = np.concatenate([floor, obj])
    is_obj = np.r_[np.zeros(4000, bool), np.ones(800, bool)]
    return means, is_obj, np.r_[lum, np.zeros(800)]


def test_shadow_zone_gain_is_the_darkening_under_the_object():
    import cv2

    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    for dark in (0.5, 0.7):
        means, is_obj, lum = _floor(dark)
        zones = shadow_zones(cv2, plane, means, is_obj, [~is_obj], lum, np.array([-2.0, -2, -0.1]),
                             np.array([2.0, 2, 1.0]), 0.04, 1)
        assert len(zones) == 1
        assert abs(zones[0].gain - 1 / dark) < 0.1 * (1 / dark), (dark, zones[0].gain)
        inside = zones[0].inside(means[~is_obj])
        under = np.all(np.abs(means[~is_obj, :2]) < 0.45, axis=1)
        assert inside[under].all() and not inside[np.any(np.abs(means[~is_obj, :2]) > 0.8, axis=1)].any()


def test_no_shadow_zone_where_the_floor_under_the_object_is_not_darker():
    import cv2

    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    means, is_obj, lum = _floor(1.0)
    zones = shadow_zones(cv2, plane, means, is_obj, [~is_obj], lum, np.array([-2.0, -2, -0.1]),
                         np.array([2.0, 2, 1.0]), 0.04, 1)
    assert zones == []


def test_split_shadow_zone_brightens_only_the_shadowed_part_by_its_own_ratio():
    import cv2

    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    means, is_obj, lum = _floor(0.5, seed=2)
    lit_half = (means[:, 0] > 0) & (means[:, 2] == 0)  # half the floor under the object is lit
    base = np.where(lit_half & np.all(np.abs(means[:, :2]) < 0.5, axis=1), lum / 0.5, lum)
    lo, hi = np.array([-2.0, -2, -0.1]), np.array([2.0, 2, 1.0])
    whole = shadow_zones(cv2, plane, means, is_obj, [~is_obj], base, lo, hi, 0.04, 1)
    split = shadow_zones(cv2, plane, means, is_obj, [~is_obj], base, lo, hi, 0.04, 1, split=True)
    assert len(whole) == 1 and len(split) == 1
    assert whole[0].gain < 1.6  # diluted by the lit half
    assert abs(split[0].gain - 2.0) < 0.35, split[0].gain
    assert 0.4 < split[0].below < 0.6  # the ring's 10th percentile: lit floor is 0.5-0.7


def test_shadow_from_data_follows_the_dark_region_beyond_the_cover_not_a_separate_one():
    import cv2

    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    means, is_obj, lum = _floor(1.0, seed=3)
    x, y, flat = means[:, 0], means[:, 1], ~is_obj
    shadow = flat & (x > -0.5) & (x < 0.9) & (np.abs(y) < 0.5)  # a point light's: beside the cover too
    patch = flat & (x > -1.0) & (x < -0.8) & (np.abs(y) < 0.3)  # dark, near, but not connected
    lum = np.where(shadow | patch, 0.6 * lum, lum)
    lo, hi = np.array([-2.0, -2, -0.1]), np.array([2.0, 2, 1.0])
    zones = shadow_zones(cv2, plane, means, is_obj, [flat], lum, lo, hi, 0.04, 3, dark_ratio=0.8)
    assert len(zones) == 1
    z = zones[0]
    assert abs(z.gain - 1 / 0.6) < 0.1 / 0.6, z.gain
    inside = z.inside(means)
    beyond = shadow & (x > 0.7) & (x < 0.85) & (np.abs(y) < 0.45)  # outside the grown cover (0.62)
    assert inside[beyond].mean() > 0.9
    assert not inside[patch & (x > -0.97) & (x < -0.83)].any()
    cover_zone = shadow_zones(cv2, plane, means, is_obj, [flat], lum, lo, hi, 0.04, 3)[0]
    assert not cover_zone.inside(means)[beyond].any()  # the grown cover alone misses it


def test_sharp_samples_keep_a_fine_pattern_that_rounding_and_blurring_wash_out():
    import cv2

    rng = np.random.default_rng(0)
    h, w = 40, 60
    f = lambda u, v: 128 + 100 * np.sign(np.sin(2 * np.pi * u / 3.0))  # noqa: E731  stripes of 1.5 texels
    spots = rng.uniform([0, 0], [w - 1, h - 1], (3 * h * w, 2))
    colours = f(spots[:, 0], spots[:, 1])[:, None].repeat(3, 1)
    known = np.ones((h, w), bool)
    known[:, :5] = False
    # the old texture: samples rounded to their texel, averaged, blurred by 0.8 texel
    acc, cnt = np.zeros((h, w, 3)), np.zeros((h, w))
    i, j = np.round(spots[:, 1]).astype(int), np.round(spots[:, 0]).astype(int)
    np.add.at(acc, (i, j), colours)
    np.add.at(cnt, (i, j), 1.0)
    old = cv2.GaussianBlur(acc, (0, 0), 0.8) / np.maximum(cv2.GaussianBlur(cnt, (0, 0), 0.8), 1e-9)[..., None]
    new = sharp_samples(spots, colours, known, 0.25, old)
    vv, uu = np.mgrid[0:h, 0:w]
    truth = f(uu, vv)
    sel = known & (np.abs(np.sin(2 * np.pi * uu / 3.0)) > 0.5)  # away from the stripes' edges
    err_new = np.abs(new[..., 0] - truth)[sel].mean()
    err_old = np.abs(old[..., 0] - truth)[sel].mean()
    assert err_new < 0.5 * err_old, (err_new, err_old)
    assert np.array_equal(new[~known], old[~known])  # not known: the fallback


def test_no_shadow_from_data_on_a_plane_the_object_straddles():
    import cv2

    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    means, is_obj, lum = _floor(0.6, seed=4)  # darker under the object, as a shadow would be
    lo, hi = np.array([-2.0, -2, -1.0]), np.array([2.0, 2, 1.0])
    assert len(shadow_zones(cv2, plane, means, is_obj, [~is_obj], lum, lo, hi, 0.04, 3, dark_ratio=0.8)) == 1
    means[is_obj, 2] -= 0.6  # now the object reaches through the plane (a desk top at its height)
    assert shadow_zones(cv2, plane, means, is_obj, [~is_obj], lum, lo, hi, 0.04, 3, dark_ratio=0.8) == []


_BASIS = np.array([[4.31, 4.27], [4.27, -4.31]])  # a centred lattice, periods of 6.07 texels: off the texel grid


def _dots(uv: np.ndarray, basis=_BASIS) -> np.ndarray:
    """Dark dots at the lattice points (radius 0.22 of the cell) on a light ground: [M] luminance."""
    ph = np.mod(uv @ np.linalg.inv(basis), 1.0)
    return 180.0 - 90.0 * (np.hypot(*(ph - 0.5).T) < 0.22)


def _plane_samples(value, h=70, w=90, seed=0):
    """Views' samples of a plane texture at random exact spots, 3 a texel, outside a hidden square
    (rows 25-45, columns 35-60), and the texture they give (the rounded texel means)."""
    rng = np.random.default_rng(seed)
    spots = rng.uniform([0, 0], [w - 1, h - 1], (3 * h * w, 2))
    hide = (spots[:, 1] > 24.5) & (spots[:, 1] < 45.5) & (spots[:, 0] > 34.5) & (spots[:, 0] < 60.5)
    spots = spots[~hide]
    lum = value(spots) + rng.normal(0, 6, len(spots))
    acc, cnt = np.zeros((h, w)), np.zeros((h, w))
    i, j = np.round(spots[:, 1]).astype(int), np.round(spots[:, 0]).astype(int)
    np.add.at(acc, (i, j), lum)
    np.add.at(cnt, (i, j), 1.0)
    known = cnt > 0
    tex = np.where(known, acc / np.maximum(cnt, 1), 0.0)
    return spots, lum, tex, known


def test_fit_lattice_finds_periods_off_the_texel_grid_and_its_motif_continues_the_dots_in_phase():
    spots, lum, tex, known = _plane_samples(_dots)
    detail = np.where(known, tex - tex[known].mean(), 0.0)
    lat = fit_lattice(detail, known, spots, lum - lum.mean())
    assert lat is not None and lat.r2 > 0.5, lat
    # the same lattice: the true periods are integer combinations of the found ones, to 0.03 texel
    ij = _BASIS @ np.linalg.inv(lat.basis)
    assert np.abs(ij - np.round(ij)).max() < 0.03 / 4.3, (lat.basis, ij)
    assert abs(abs(np.linalg.det(lat.basis)) - abs(np.linalg.det(_BASIS))) < 0.02 * abs(np.linalg.det(_BASIS))
    # the motif (as the fill folds it: relative to the mean) predicts the hidden dots
    mean = lum.mean()
    from semantic.edit import _fold

    lat.motif = _fold(lat.phase(spots), (lum / mean - 1.0)[:, None], 16)[0]
    vv, uu = np.mgrid[25:46, 35:61]
    hidden = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
    pred = mean * (1 + lat.at(hidden)[:, 0])
    truth = _dots(hidden)
    assert np.corrcoef(pred, truth)[0, 1] > 0.8
    assert np.abs(pred - truth).mean() < 0.4 * np.abs(mean - truth).mean()  # far better than a flat fill
    # the integer texel offsets of the autocorrelation copy the dots out of phase
    offsets = dominant_offsets(np.repeat(detail[..., None], 3, -1), known, count=8)
    out, _ = offset_fill(np.repeat(tex[..., None], 3, -1), known, np.ones_like(known), offsets)
    copied = out[vv, uu, 0].ravel()
    assert np.abs(pred - truth).mean() < 0.7 * np.abs(copied - truth).mean()


def test_fit_lattice_finds_nothing_to_fold_in_noise():
    rng = np.random.default_rng(3)
    field = rng.normal(0, 30, (70, 90))
    value = lambda uv: field[np.clip(np.round(uv[:, 1]).astype(int), 0, 69), np.clip(np.round(uv[:, 0]).astype(int), 0, 89)]  # noqa: E731
    spots, lum, tex, known = _plane_samples(value, seed=4)
    lat = fit_lattice(np.where(known, tex - tex[known].mean(), 0.0), known, spots, lum - lum.mean())
    assert lat is None or lat.r2 < 0.1, lat
    assert fold_r2(_BASIS, spots, lum - lum.mean()) < 0.05


def test_lattice_motif_is_periodic_and_bilinear():
    motif = np.zeros((1, 4, 4))
    motif[0, 1, 2] = 1.0
    lat = Lattice(np.array([[4.0, 0.0], [0.0, 8.0]]), 1.0, motif)
    at_bin = np.array([[1.5, 2.5]]) / 4 @ lat.basis  # the centre of bin (1, 2) in texel coordinates
    assert lat.at(at_bin)[0, 0] == 1.0
    assert lat.at(at_bin + lat.basis[0] * 3 - lat.basis[1] * 2)[0, 0] == 1.0  # a lattice vector away: the same
    assert lat.at(at_bin + np.array([[0.5, 0.0]]) @ lat.basis / 4)[0, 0] == 0.5  # half a bin over: halfway


def test_planes_behind_drop_a_shelf_in_front_of_the_object_but_not_the_floor_behind_it():
    h, w = 4, 6
    footprint = np.zeros((h, w), bool)
    footprint[1:3, 1:4] = True
    front = np.full((h, w), 3.0)  # the object's (or outside it, the room's) rendered depth
    floor = np.full((h, w), 3.5)  # behind the object
    shelf = np.full((h, w), 2.6)  # a table top's plane crossing the object's box in front of it
    pd = np.stack([floor, shelf, np.full((h, w), np.inf)])
    out = planes_behind(pd, front, footprint)
    assert np.array_equal(out[0], floor)  # behind: kept everywhere
    assert np.isinf(out[1][footprint]).all() and np.array_equal(out[1][~footprint], shelf[~footprint])
    assert np.isinf(out[2]).all()
    assert np.array_equal(np.argmin(out, 0)[footprint], np.zeros(footprint.sum()))  # the hole is the floor's
    near = planes_behind(np.stack([np.full((h, w), 2.95)]), front, footprint)  # within 3 %: the surface it stood on
    assert np.isfinite(near).all()


def _lit_floor(light, shadowed=True, seed=0, n=6000):
    """A floor (z = 0) of noisy albedo lit by a point light at `light` (ambient + Lambert, a hard shadow
    of 0.35 where a table top at z 0.7 over |x|, |y| < 0.4 blocks it), and the top's Gaussians."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-2.5, 2.5, (n, 2)), np.zeros(n)]
    g = np.linspace(-0.4, 0.4, 17)
    top = np.array([[x, y, z] for x in g for y in g for z in (0.68, 0.72)])
    lam = (light[2] - floor[:, 2]) / np.linalg.norm(light[None] - floor, axis=1)
    at_top = floor + (0.7 / light[2]) * (light[None] - floor)  # where the segment to the light crosses z 0.7
    blocked = np.all(np.abs(at_top[:, :2]) < 0.4, 1) if shadowed else np.zeros(n, bool)
    albedo = 0.6 * (1 + 0.1 * rng.normal(size=n))
    lum = albedo * (0.38 + 0.85 * lam * np.where(blocked, 0.35, 1.0))
    means = np.concatenate([floor, top])
    is_obj = np.r_[np.zeros(n, bool), np.ones(len(top), bool)]
    return means, is_obj, np.r_[lum, np.zeros(len(top))], blocked, albedo * (0.38 + 0.85 * lam)


def test_light_shadow_finds_the_light_and_lifts_its_shadow_to_the_lit_floor():
    from semantic.edit import estimate_light_shadow

    light = np.array([0.6, -0.4, 2.0])
    means, is_obj, lum, blocked, lit = _lit_floor(light)
    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    ls = estimate_light_shadow(plane, means, is_obj, [~is_obj], lum, np.array([-2.5, -2.5, 0.8]),
                               np.array([2.5, 2.5, 2.6]), 0.025, samples=1500, viewer=np.array([0.0, 0.0, 1.5]))
    assert ls is not None and 0 in ls.gains
    assert np.linalg.norm(ls.light - light) < 0.5, ls.light
    floor = means[~is_obj]
    got = ls.blocked(floor)
    assert (got == blocked).mean() > 0.97, (got == blocked).mean()  # the shadow's outline, to a cell or so
    lifted = lum[~is_obj][got] * ls.gain(0, floor[got])
    err_lifted = np.abs(lifted - lit[got]).mean()
    err_dark = np.abs(lum[~is_obj][got] - lit[got]).mean()
    assert err_lifted < 0.25 * err_dark, (err_lifted, err_dark)


def test_light_shadow_with_others_leaves_another_things_shadow_dark():
    """`LightShadow.others` (`light_others`): a seat at the table casts its own shadow on the floor;
    what it shadows is not lifted (the removal leaves the seat and its shadow)."""
    from semantic.edit import estimate_light_shadow, occupancy

    light = np.array([0.6, -0.4, 2.0])
    means, is_obj, _, table_blocked, _ = _lit_floor(light)
    rng = np.random.default_rng(5)
    floor = means[~is_obj]
    g = np.linspace(-0.25, 0.25, 11)
    seat = np.array([[0.2 + x, 0.65 + y, z] for x in g for y in g for z in (0.43, 0.47)])
    at_seat = floor + (0.45 / light[2]) * (light[None] - floor)
    seat_blocked = np.all(np.abs(at_seat[:, :2] - [0.2, 0.65]) < 0.25, 1)
    lam = (light[2] - floor[:, 2]) / np.linalg.norm(light[None] - floor, axis=1)
    albedo = 0.6 * (1 + 0.1 * rng.normal(size=len(floor)))
    lum = albedo * (0.38 + 0.85 * lam * np.where(table_blocked | seat_blocked, 0.35, 1.0))
    all_means = np.concatenate([means, seat])
    is_obj = np.r_[is_obj, np.zeros(len(seat), bool)]
    on_floor = np.r_[np.ones(len(floor), bool), np.zeros(len(means) - len(floor) + len(seat), bool)]
    lum_all = np.r_[lum, np.zeros(len(all_means) - len(floor))]
    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    ls = estimate_light_shadow(plane, all_means, is_obj, [on_floor], lum_all, np.array([-2.5, -2.5, 0.8]),
                               np.array([2.5, 2.5, 2.6]), 0.025, samples=1500, viewer=np.array([0.0, 0.0, 1.5]))
    assert ls is not None and 0 in ls.gains
    assert np.linalg.norm(ls.light - light) < 0.5, ls.light
    assert ls.blocked(floor)[table_blocked & seat_blocked].all()  # without the seat: lifted there too
    ls.others = occupancy(seat, ls.cell, grow=0)
    got = ls.blocked(floor)
    want = table_blocked & ~seat_blocked
    assert (table_blocked & seat_blocked).sum() > 10  # the two shadows overlap
    assert (got == want).mean() > 0.97, (got == want).mean()
    assert got[seat_blocked].mean() < 0.05, got[seat_blocked].mean()  # the seat's shadow stays dark


def test_light_search_with_occluders_finds_the_light_another_things_shadow_misleads():
    """`occluders` (`light_search_others`): a bench beside the table casts a large shadow of its own;
    left out of the search, that shadow is darkening no light explains and the light found is far
    off; counted as shadow, the light is found near its place and the table's shadow lifts nearer the
    lit floor."""
    from semantic.edit import estimate_light_shadow

    light = np.array([0.6, -0.4, 2.0])
    means, is_obj, _, table_blocked, lit = _lit_floor(light)
    rng = np.random.default_rng(5)
    floor = means[~is_obj]
    g = np.linspace(-0.5, 0.5, 15)
    bench = np.array([[x, 0.9 + y, z] for x in g for y in g for z in (0.48, 0.52)])
    at_bench = floor + (0.5 / light[2]) * (light[None] - floor)
    bench_blocked = np.all(np.abs(at_bench[:, :2] - [0.0, 0.9]) < 0.5, 1)
    lam = (light[2] - floor[:, 2]) / np.linalg.norm(light[None] - floor, axis=1)
    albedo = 0.6 * (1 + 0.1 * rng.normal(size=len(floor)))
    lum = albedo * (0.38 + 0.85 * lam * np.where(table_blocked | bench_blocked, 0.35, 1.0))
    lit = albedo * (0.38 + 0.85 * lam)
    all_means = np.concatenate([means, bench])
    is_table = np.r_[is_obj, np.zeros(len(bench), bool)]
    on_floor = np.r_[np.ones(len(floor), bool), np.zeros(len(all_means) - len(floor), bool)]
    lum_all = np.r_[lum, np.zeros(len(all_means) - len(floor))]
    is_bench = np.r_[np.zeros(len(means), bool), np.ones(len(bench), bool)]
    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    found = {}
    for name, occluders in (("alone", None), ("with the bench", is_bench)):
        found[name] = estimate_light_shadow(plane, all_means, is_table, [on_floor], lum_all, np.array([-2.5, -2.5, 0.8]),
                                            np.array([2.5, 2.5, 2.6]), 0.025, samples=1500,
                                            viewer=np.array([0.0, 0.0, 1.5]), occluders=occluders)
        assert found[name] is not None and 0 in found[name].gains
    assert np.linalg.norm(found["alone"].light - light) > 0.5, found["alone"].light
    assert np.linalg.norm(found["with the bench"].light - light) < 0.3, found["with the bench"].light
    mine = table_blocked & ~bench_blocked  # the table's shadow the removal lifts

    def err(ls):
        return np.abs(lum[mine] * ls.gain(0, floor[mine]) - lit[mine]).mean()

    assert err(found["with the bench"]) < 0.75 * err(found["alone"]), (err(found["with the bench"]), err(found["alone"]))


def test_no_light_shadow_on_a_floor_without_a_shadow():
    from semantic.edit import estimate_light_shadow

    means, is_obj, lum, _, _ = _lit_floor(np.array([0.6, -0.4, 2.0]), shadowed=False, seed=1)
    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    assert estimate_light_shadow(plane, means, is_obj, [~is_obj], lum, np.array([-2.5, -2.5, 0.8]),
                                 np.array([2.5, 2.5, 2.6]), 0.025, samples=1500,
                                 viewer=np.array([0.0, 0.0, 1.5])) is None


def test_shadow_blocked_is_the_segment_through_the_occupied_cells():
    from semantic.edit import occupancy, shadow_blocked

    origin, occ = occupancy(np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]]), 0.05, grow=0)
    light = np.array([0.0, 0.0, 3.0])
    pts = np.array([[0.02, 0.01, 0.0], [1.0, 0.0, 0.0], [0.02, 0.01, 2.0]])  # under, beside, above the cells
    assert shadow_blocked(pts, light, origin, 0.05, occ).tolist() == [True, False, False]


def test_shadow_blocked_marches_in_groups_as_in_one():
    """The segments marched in groups of like length (`group`) give, sample for sample, the answer
    of one march of them all, with segments of every length through a cloud's cells."""
    from semantic.edit import occupancy, shadow_blocked

    rng = np.random.default_rng(4)
    cloud = rng.uniform(-0.5, 0.5, (2000, 3)) * [1.5, 0.6, 0.4] + [0.2, -0.3, 0.8]
    origin, occ = occupancy(cloud, 0.03, grow=0)
    pts = np.c_[rng.uniform(-3, 3, (3000, 2)), np.zeros(3000)]
    light = np.array([0.3, -0.2, 2.2])
    one = shadow_blocked(pts, light, origin, 0.03, occ, group=10 ** 9)
    assert 100 < one.sum() < 2900  # a shadow with lit floor around it
    for group in (1, 7, 128):
        assert np.array_equal(shadow_blocked(pts, light, origin, 0.03, occ, group=group), one), group
    assert np.array_equal(shadow_blocked(pts, light, origin, 0.03, occ, chunk=500), one)


def test_robust_shading_continues_the_lit_gradient_under_a_shadowed_hole():
    from semantic.edit import robust_shading

    rng = np.random.default_rng(3)
    h, w = 60, 90
    i, j = np.mgrid[0:h, 0:w].astype(float)
    lit = 120.0 + 0.8 * j - 0.3 * i + 0.004 * (j - 40) ** 2  # a smooth shading across the plane
    shadow = (np.abs(i - 30) < 14) & (np.abs(j - 45) < 20)  # the object's shadow around its hole
    hole = (np.abs(i - 30) < 9) & (np.abs(j - 45) < 14)
    tex = lit * np.where(shadow, 0.6, 1.0) * (1 + 0.08 * rng.normal(size=(h, w)))
    tex = np.repeat(tex[..., None], 3, -1)
    fit = robust_shading(tex, ~hole)
    err = np.abs(fit[hole, 0] - lit[hole]).mean()
    assert err < 0.05 * lit[hole].mean(), err
    assert err < 0.25 * np.abs(0.6 * lit[hole] - lit[hole]).mean()  # not the shadowed edge's level


def test_light_check_keeps_a_real_shadow_and_refuses_a_light_fitted_to_noise():
    """`check`: the light's two-fold cross-validated gain must reach min_r2. A real shadow explains
    about as much on the held-out half; the best of ~300 lights on a few hundred noisy, unshadowed
    points explains 2 % or more on the points searched, nothing on the others."""
    from semantic.edit import estimate_light_shadow

    plane = [(np.array([0.0, 0.0, 1.0]), 0.0)]
    box = (np.array([-2.5, -2.5, 0.8]), np.array([2.5, 2.5, 2.6]))
    light = np.array([0.6, -0.4, 2.0])
    means, is_obj, lum, _, _ = _lit_floor(light)
    notes = {}
    ls = estimate_light_shadow(plane, means, is_obj, [~is_obj], lum, *box, 0.025, samples=1500,
                               viewer=np.array([0.0, 0.0, 1.5]), check=True, notes=notes)
    assert ls is not None and np.linalg.norm(ls.light - light) < 0.5
    assert ls.r2_held is not None and ls.r2_held > 0.5 * ls.r2 > 0.1, (ls.r2, ls.r2_held)
    assert not notes.get("refused")

    means, is_obj, lum, _, _ = _lit_floor(light, shadowed=False, seed=0, n=250)
    lum = lum.copy()
    lum[~is_obj] *= 1 + 0.4 * np.random.default_rng(10).normal(size=250)
    notes = {}
    assert estimate_light_shadow(plane, means, is_obj, [~is_obj], lum, *box, 0.025, samples=1500,
                                 viewer=np.array([0.0, 0.0, 1.5]), check=True, notes=notes) is None
    assert notes["refused"] and notes["r2"] >= 0.02 > notes["r2_held"], notes


def test_robust_shading_clip_holds_a_fit_continued_past_the_seen_part_within_its_range():
    """Seen only on its left third, a plane whose shading curves: the quadratic continued to the right
    runs past anything seen; `clip` holds it within 0.75..1.35 of the seen mean; degree 1 is a ramp."""
    from semantic.edit import robust_shading

    h, w = 40, 120
    i, j = np.mgrid[0:h, 0:w].astype(float)
    tex = np.repeat((100.0 + 2.0 * j - 0.04 * j ** 2)[..., None], 3, -1)  # rises, then falls off
    known = j < 40
    free = robust_shading(tex, known)
    held = robust_shading(tex, known, clip=True)
    seen = tex[known]
    assert free[~known].min() < seen.min() - 50  # the quadratic dives far below anything seen
    level = seen.mean()
    assert held.min() >= 0.75 * level - 1e-3 and held.max() <= 1.35 * level + 1e-3
    inside = (free >= 0.75 * level) & (free <= 1.35 * level)
    assert np.allclose(held[inside], free[inside], atol=1e-3)  # within the bounds: as fitted
    ramp = robust_shading(tex, known, degree=1)
    assert np.allclose(np.diff(ramp[0, :, 0]), np.diff(ramp[0, :, 0]).mean(), atol=1e-3)  # linear in j
    with pytest.raises(ValueError, match="degree"):
        robust_shading(tex, known, degree=3)


def _lit_room(light, seed=0, n=4000, noise=0.15):
    """A floor (z = 0) and a wall (y = 2.5) of noisy albedo, lit by a point light at `light` (ambient +
    Lambert, no shadow) -> (means, on_plane masks, brightness, planes)."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(-2.5, 2.5, (n, 2)), np.zeros(n)]
    wall = np.c_[rng.uniform(-2.5, 2.5, n), np.full(n, 2.5), rng.uniform(0.0, 2.5, n)]
    means = np.concatenate([floor, wall])
    normals = np.r_[np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([0.0, -1.0, 0.0], (n, 1))]
    d = light[None] - means
    lam = np.maximum((d * normals).sum(1), 0) / np.linalg.norm(d, axis=1)
    lum = 0.6 * (1 + noise * rng.normal(size=2 * n)) * (0.38 + 0.85 * lam)
    on = [np.r_[np.ones(n, bool), np.zeros(n, bool)], np.r_[np.zeros(n, bool), np.ones(n, bool)]]
    planes = [(np.array([0.0, 0.0, 1.0]), 0.0), (np.array([0.0, 1.0, 0.0]), -2.5)]
    return means, on, lum, planes


def test_light_lambert_finds_the_light_from_the_falloff_and_refuses_flat_brightness():
    """`estimate_light_lambert` (`shading_light`): the floor and the wall darken away from the light;
    the light is found near its place from their brightness alone. Where the brightness does not
    depend on the place (a flat shading under noise) no light explains anything on held-out points."""
    from semantic.edit import estimate_light_lambert

    light = np.array([0.3, -0.2, 2.0])
    means, on, lum, planes = _lit_room(light)
    box = (np.array([-2.5, -2.5, 0.5]), np.array([2.5, 2.5, 2.5]))
    viewer = np.array([0.0, -1.0, 1.5])
    notes = {}
    got = estimate_light_lambert(planes, means, on, lum, *box, viewer, notes=notes)
    assert got is not None and np.linalg.norm(got.light - light) < 0.5, got.light
    assert notes["gain"] > 0.1, notes
    # each plane's shading shape: 0.38 + 0.85 cos, relative to its value at cos = 1
    for k in (0, 1):
        a, c = got.shape[k]
        assert abs(a - 0.38 / 1.23) < 0.08 and abs(a + c - 1.0) < 1e-9, got.shape
    # a shadow (darker by 0.35 on a patch of the floor) is left out by the robust rounds
    shadowed = lum.copy()
    patch = on[0] & (np.abs(means[:, 0] - 1.0) < 0.5) & (np.abs(means[:, 1] + 1.0) < 0.5)
    shadowed[patch] *= 0.45
    got = estimate_light_lambert(planes, means, on, shadowed, *box, viewer)
    assert got is not None and np.linalg.norm(got.light - light) < 0.5, got.light
    flat = 0.6 * (1 + 0.15 * np.random.default_rng(2).normal(size=len(lum)))
    notes = {}
    assert estimate_light_lambert(planes, means, on, flat, *box, viewer, notes=notes) is None
    assert notes["gain"] < 0.05, notes
    assert estimate_light_lambert(planes, means[:100], [m[:100] for m in on], lum[:100], *box, viewer) is None


def test_light_lambert_with_a_given_light_fits_each_planes_shape_and_none_behind_it():
    """`light=` (`scene_light`: the light found on the scene's large planes): no search and no check,
    each plane's a : c fitted with that light; a plane the light stands behind (as the views see it)
    gets no shape, so its polynomial is kept."""
    from semantic.edit import estimate_light_lambert

    light = np.array([0.3, -0.2, 2.0])
    means, on, lum, planes = _lit_room(light)
    rng = np.random.default_rng(3)
    screen = np.c_[rng.uniform(-2, 2, 800), np.full(800, -0.5), rng.uniform(0, 2, 800)]  # y = -0.5; light at y -0.2
    means = np.r_[means, screen]
    lum = np.r_[lum, 0.6 * (1 + 0.15 * rng.normal(size=800))]
    on = [np.r_[m, np.zeros(800, bool)] for m in on] + [np.r_[np.zeros(len(on[0]), bool), np.ones(800, bool)]]
    planes = planes + [(np.array([0.0, 1.0, 0.0]), 0.5)]
    box = (np.array([-2.5, -2.5, 0.5]), np.array([2.5, 2.5, 2.5]))
    viewer = np.array([0.0, -1.0, 1.5])
    got = estimate_light_lambert(planes, means, on, lum, *box, viewer, light=light)
    assert got is not None and np.array_equal(got.light, light) and np.isnan(got.gain)
    assert sorted(got.shape) == [0, 1], got.shape  # the screen faces the views, the light is behind it
    for k in (0, 1):
        a, c = got.shape[k]
        assert abs(a - 0.38 / 1.23) < 0.08 and abs(a + c - 1.0) < 1e-9, got.shape


def test_shared_lambert_shape_is_one_ratio_for_planes_of_different_colours():
    """`shared_lambert_shape` (`shared_shape`): a floor and a wall of different colours under one
    light share its ambient : Lambert ratio (0.38 : 0.85): the fit finds it, each plane's colour its
    own. A light behind every plane gives none."""
    from semantic.edit import shared_lambert_shape

    light = np.array([0.3, -0.2, 2.0])
    means, on, lum, planes = _lit_room(light, noise=0.1)
    lum = np.where(on[1], 1.7 * lum, lum)  # the wall brighter than the floor
    viewer = np.array([0.0, -1.0, 1.5])
    a, c = shared_lambert_shape(planes, means, on, lum, light, viewer)
    assert abs(a - 0.38 / 1.23) < 0.04 and abs(a + c - 1.0) < 1e-9, (a, c)
    below = np.array([0.3, -0.2, -1.0])  # under the floor, and the wall faces the views: it lights neither
    assert shared_lambert_shape(planes[:1], means, on[:1], lum, below, viewer) is None


def test_robust_shading_with_a_light_continues_the_falloff_past_the_seen_part():
    """Seen only near the light's foot, a floor whose shading falls off towards the far wall: a colour
    times the light's shading shape continues the falloff there; the quadratic, fitted to the seen
    part, does not."""
    from semantic.edit import _lambert, robust_shading

    light = np.array([0.0, 0.0, 2.0])
    h, w = 50, 150  # texels of 4 cm from (-1, -1) to (5, 1)
    i, j = np.mgrid[0:h, 0:w].astype(float)
    pts = np.c_[-1.0 + 0.04 * j.ravel(), -1.0 + 0.04 * i.ravel(), np.zeros(h * w)]
    lam = _lambert([(np.array([0.0, 0.0, 1.0]), 0.0)], 0, pts, light).reshape(h, w)
    lit = 200.0 * (0.38 + 0.85 * lam)
    rng = np.random.default_rng(1)
    tex = np.repeat((lit * (1 + 0.05 * rng.normal(size=(h, w))))[..., None], 3, -1)
    known = j < 50  # x < 1
    far = j >= 110  # x > 3.4: far from the light
    poly = robust_shading(tex, known)
    by_light = robust_shading(tex, known, basis=0.38 + 0.85 * lam)
    err_light = np.abs(by_light[far, 0] - lit[far]).mean()
    err_poly = np.abs(poly[far, 0] - lit[far]).mean()
    assert err_light < 0.03 * lit[far].mean(), err_light
    assert err_light < 0.5 * err_poly, (err_light, err_poly)


def test_plane_pixels_exclusive_leaves_out_pixels_that_match_two_planes():
    from semantic.edit import _plane_pixels

    depth = np.array([[2.0, 2.0, 2.0]])
    alpha = np.ones_like(depth)
    planes = np.array([[[2.01, 2.02, 3.0]],   # plane 0: the pixels' surface in columns 0, 1
                       [[2.05, 2.9, 2.03]]])  # plane 1: within 4 % in columns 0 and 2
    allowed = np.ones(depth.shape, bool)
    assert _plane_pixels(planes, depth, alpha, 0.04, 0.5, allowed).tolist() == [[0, 0, 1]]
    assert _plane_pixels(planes, depth, alpha, 0.04, 0.5, allowed, exclusive=True).tolist() == [[-1, 0, 1]]


def _bed_corner(rng):
    """A floor (z = 0), a back wall (y = 3) and a wide table top (z = 0.76) in front, around an
    object standing on the floor against the wall whose headboard reaches 1.05 (through the table
    top's plane); the table top has more points than the wall."""
    floor = np.c_[rng.uniform(0, 3, (900, 2)), np.zeros(900)]
    wall = np.c_[rng.uniform(0, 3, 300), np.full(300, 3.0), rng.uniform(1.05, 2.0, 300)]
    table = np.c_[rng.uniform(0, 3, 500), rng.uniform(0, 1.2, 500), np.full(500, 0.76)]
    bed = np.r_[np.c_[rng.uniform(1, 2, (400, 2)) + [0, 0.9], rng.uniform(0.05, 0.54, 400)],  # the mattress
                np.c_[rng.uniform(1, 2, 120), np.full(120, 2.95), rng.uniform(0.05, 1.05, 120)]]  # the headboard
    return np.r_[floor, wall, table], bed


def test_one_sided_tells_a_surface_the_object_stood_on_from_a_plane_through_it():
    from semantic.edit import one_sided

    _, bed = _bed_corner(np.random.default_rng(0))
    up = np.array([0.0, 0.0, 1.0])
    assert one_sided(bed, up, 0.0, 0.02)  # the floor: all of it above
    assert one_sided(bed, np.array([0.0, 1.0, 0.0]), -3.0, 0.02)  # the wall: all of it in front
    assert not one_sided(bed, up, -0.45, 0.02)  # a plane through the mattress
    # the table top's plane: only the headboard's upper part (~ 7 %) above it
    assert one_sided(bed, up, -0.76, 0.02, minority=0.1)
    assert not one_sided(bed, up, -0.76, 0.02, minority=0.05)


def test_camera_side_keeps_the_surfaces_behind_the_object_and_refuses_a_table_top_above_it():
    from semantic.edit import camera_side, one_sided

    _, bed = _bed_corner(np.random.default_rng(0))
    up, wall_n = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    cams = np.c_[np.linspace(0.5, 2.5, 8), np.full(8, 0.3), np.full(8, 1.5)]  # in the room, 1.5 m up
    assert camera_side(bed, up, 0.0, cams, 0.02)  # the floor: the bed stands above it, the cameras too
    assert camera_side(bed, wall_n, -3.0, cams, 0.02)  # the wall: the bed in front of it, on the room side
    assert camera_side(bed, -wall_n, 3.0, cams, 0.02)  # the sign of the normal does not matter
    # the table top's plane at 0.76 m: the headboard's top reaches above it, so one_sided keeps it,
    # but the bed lies below it and the cameras look down on it from above
    assert one_sided(bed, up, -0.76, 0.02)
    assert not camera_side(bed, up, -0.76, cams, 0.02)
    assert not camera_side(bed, -up, 0.76, cams, 0.02)
    # cameras below that plane (looking up at its underside) would see the bed in front of it
    assert camera_side(bed, up, -0.76, cams * [1, 1, 0.2], 0.02)
    # a flat object lying on the plane is on neither side: kept
    assert camera_side(np.c_[np.random.default_rng(1).uniform(0, 1, (50, 2)), np.zeros(50)], up, 0.0, cams, 0.02)


def test_the_camera_side_rule_leaves_the_table_top_out_and_finds_the_wall():
    from semantic.edit import camera_side, fit_planes

    rng = np.random.default_rng(1)
    pts, bed = _bed_corner(rng)
    cams = np.c_[np.linspace(0.5, 2.5, 8), np.full(8, 0.3), np.full(8, 1.5)]
    normal_of = lambda planes: [tuple(np.round(np.abs(n), 1)) for n, _ in planes]  # noqa: E731
    refused = []
    kept = fit_planes(pts, tol=0.02, min_inliers=100, max_planes=2, rng=np.random.default_rng(0),
                      accept=lambda n, d: camera_side(bed, n, d, cams, 0.02), rejected=refused)
    assert normal_of(kept) == [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0)]  # the floor, then the wall
    assert len(refused) == 1 and abs(abs(refused[0][1]) - 0.76) < 0.01


def test_fit_planes_goes_on_past_a_refused_plane_to_the_wall_behind():
    from semantic.edit import fit_planes, one_sided

    rng = np.random.default_rng(1)
    pts, bed = _bed_corner(rng)
    bed = np.r_[bed, np.c_[rng.uniform(1, 2, 60), np.full(60, 2.95), rng.uniform(0.8, 1.05, 60)]]  # a taller headboard
    normal_of = lambda planes: [tuple(np.round(np.abs(n), 1)) for n, _ in planes]  # noqa: E731
    plain = fit_planes(pts, tol=0.02, min_inliers=100, max_planes=2, rng=np.random.default_rng(0))
    assert normal_of(plain) == [(0.0, 0.0, 1.0), (0.0, 0.0, 1.0)]  # the floor, then the table top
    refused = []
    kept = fit_planes(pts, tol=0.02, min_inliers=100, max_planes=2, rng=np.random.default_rng(0),
                      accept=lambda n, d: one_sided(bed, n, d, 0.02), rejected=refused)
    assert normal_of(kept) == [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0)]  # the floor, then the wall
    assert len(refused) == 1 and abs(abs(refused[0][1]) - 0.76) < 0.01  # the table top, left out
    assert abs(abs(kept[1][1]) - 3.0) < 0.01


def test_opaque_refuses_a_plane_of_chair_seats_the_floor_is_seen_through_and_keeps_the_walls():
    from semantic.edit import camera_side, fit_planes, one_sided, opaque

    # a table (top at 0.75 m, four legs) with four chairs around it (seats at 0.48 m), on a floor
    # seen all around and under it, in front of a wall; the cameras stand in the room, 1.5 m up
    rng = np.random.default_rng(2)
    floor = np.c_[rng.uniform(-1.5, 1.5, (1200, 2)), np.zeros(1200)]
    wall = np.c_[rng.uniform(-1.5, 1.5, 300), np.full(300, 1.6), rng.uniform(0.0, 2.0, 300)]
    seats = np.concatenate([np.c_[rng.uniform(-0.2, 0.2, (80, 2)) + c, np.full(80, 0.48)]
                            for c in ([-0.9, 0.0], [0.9, 0.0], [0.0, -0.9], [0.0, 0.9])])
    top = np.c_[rng.uniform(-0.5, 0.5, (300, 2)), np.full(300, 0.75)]
    legs = np.concatenate([np.c_[np.full((10, 2), c), rng.uniform(0.0, 0.75, 10)]
                           for c in ([-0.45, -0.45], [0.45, -0.45], [-0.45, 0.45], [0.45, 0.45])])
    table = np.r_[top, legs]
    around = np.r_[floor, wall, seats]
    cams = np.c_[np.linspace(-1.2, 1.2, 8), np.full(8, -1.3), np.full(8, 1.5)]
    up = np.array([0.0, 0.0, 1.0])
    tol = 0.02
    # the seats' plane: the table stands above it, on the cameras' side, with hardly a leg below:
    # one_sided and camera_side take it for a surface the table stood on
    assert one_sided(table, up, -0.48, tol) and camera_side(table, up, -0.48, cams, tol)
    # but the floor is seen below it: more than a quarter of its inliers behind it
    assert not opaque(around, up, -0.48, cams, tol, 0.25)
    assert not opaque(around, -up, 0.48, cams, tol, 0.25)  # the sign of the normal does not matter
    assert opaque(around, up, 0.0, cams, tol, 0.25)  # the floor hides what is under it
    assert opaque(around, np.array([0.0, 1.0, 0.0]), -1.6, cams, tol, 0.25)  # the wall too
    # in the search: the floor, the seats refused, then the wall (the seats first without the rule)
    normal_of = lambda planes: [tuple(np.round(np.abs(n), 1)) for n, _ in planes]  # noqa: E731
    plain = fit_planes(around, tol=tol, min_inliers=100, max_planes=2, rng=np.random.default_rng(0),
                       accept=lambda n, d: one_sided(table, n, d, tol) and camera_side(table, n, d, cams, tol))
    assert normal_of(plain) == [(0.0, 0.0, 1.0), (0.0, 0.0, 1.0)]
    refused = []
    kept = fit_planes(around, tol=tol, min_inliers=100, max_planes=2, rng=np.random.default_rng(0),
                      accept=lambda n, d: (one_sided(table, n, d, tol) and camera_side(table, n, d, cams, tol)
                                           and opaque(around, n, d, cams, tol, 0.25)), rejected=refused)
    assert normal_of(kept) == [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0)]
    assert len(refused) == 1 and abs(abs(refused[0][1]) - 0.48) < 0.01


@pytest.mark.parametrize("field, value", [("max_planes", 0), ("shading_degree", 3), ("iterations", -1), ("residue_grow", -1),
                                          ("stripes_sigma", -1.0), ("stripes_min_r2", 1.5), ("shading_low", 1.0),
                                          ("shading_high", 0.9), ("stripes_row", -0.5), ("stripes_fine_min_r2", 2.0),
                                          ("others_weight", 0.0), ("others_weight", 1.5), ("residue_colour", -0.1),
                                          ("residue_colour", 1.5), ("residue_rounds", -1), ("residue_reach", 0.0),
                                          ("residue_join_cell", 0.0), ("residue_off", 0.0),
                                          ("plane_min_share", 0.0), ("plane_min_share", 1.5), ("opaque_behind", -0.1),
                                          ("bridge_reach", -1), ("light_min_gain", -0.1), ("light_min_gain", 1.5),
                                          ("scene_planes", 0), ("scene_plane_share", 0.0), ("scene_plane_share", 1.5)])
def test_check_options_names_the_field_it_refuses(field, value):
    from semantic.edit import EditOptions, check_options

    check_options(EditOptions())
    with pytest.raises(ValueError, match=field.replace("iterations", "--iterations")):
        check_options(EditOptions(**{field: value}))


def test_colour_grown_follows_the_object_in_place_and_colour_and_stops_at_a_colour_change():
    from semantic.edit import colour_grown

    # a blue bed along x, Gaussians 0.05 apart: 0..19 selected (the seeds), its blue foot 20..29
    # (candidates the features called wall), then white wall Gaussians touching it, 30..49 (candidates too)
    i = np.arange(50)
    means = np.stack([0.05 * i, np.zeros(50), np.full(50, 0.5)], 1)
    blue, white = np.array([0.2, 0.3, 0.7]), np.array([0.9, 0.9, 0.85])
    colours = np.where((i < 30)[:, None], blue, white) + 0.01 * np.sin(0.35 * i)[:, None]
    seeds = i < 20
    cand = ~seeds
    took = colour_grown(means, colours, seeds, cand, radius=0.12, tau=0.2, rounds=20)
    assert np.array_equal(took, (i >= 20) & (i < 30))  # the foot, not the wall, never a seed
    # a round reaches `radius` (two spacings) beyond the last one's
    assert np.array_equal(colour_grown(means, colours, seeds, cand, 0.12, 0.2, 2), (i >= 20) & (i < 24))
    # what is no candidate (on a surface plane, another object's label) is neither taken nor stepped through
    gap = cand & ~((i >= 24) & (i < 27))
    assert np.array_equal(colour_grown(means, colours, seeds, gap, 0.12, 0.2, 20), (i >= 20) & (i < 24))
    # nothing: no rounds, or no candidate within reach
    assert not colour_grown(means, colours, seeds, cand, 0.12, 0.2, 0).any()
    assert not colour_grown(means, colours, seeds, cand, 0.04, 0.2, 20).any()


def test_grown_cells_reach_the_neighbouring_cells_and_no_farther():
    from semantic.edit import grown_cells

    # a row of cells 0..9 along x; the object occupies cells 3 and 4 (two Gaussians each)
    cells = np.array([[x, 0, 0] for x in range(10) for _ in range(2)], np.int64)
    selected = np.isin(cells[:, 0], [3, 4])
    for grow, want in [(0, {3, 4}), (1, {2, 3, 4, 5}), (2, {1, 2, 3, 4, 5, 6})]:
        got = set(cells[grown_cells(cells, selected, grow), 0].tolist())
        assert got == want, (grow, got)
    # the neighbourhood is 26-connected: a diagonal neighbour is one step, one two steps away is not
    cells = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 1], [0, 0, 2]], np.int64)
    assert grown_cells(cells, np.array([True, False, False, False]), 1).tolist() == [True, True, False, False]


def _planks(uv, angle, width=8.0, seed=0):
    """Planks of `width` texels running at `angle` (radians) in texel (u, v), each its own tone."""
    tone = np.random.default_rng(seed).uniform(-0.25, 0.25, 400)
    across = np.array([-np.sin(angle), np.cos(angle)])
    return tone[(np.floor(uv @ across / width) + 200).astype(int)]


@pytest.mark.parametrize("angle", [0.0, np.pi / 2, np.pi / 8, 0.3])
def test_plane_stripes_find_the_planks_and_give_a_hidden_plank_its_tone(angle):
    rng = np.random.default_rng(1)
    uv = rng.uniform(0, 120, (6000, 2))
    rel = _planks(uv, angle) + rng.normal(0, 0.05, len(uv))
    hidden = np.linalg.norm(uv - 60.0, axis=1) < 20  # the object's footprint: no sample there
    st = plane_stripes(uv[~hidden], rel[~hidden])
    assert st is not None and st.r2 > 0.7, st
    assert abs(st.normal @ np.array([-np.sin(angle), np.cos(angle)])) > np.cos(np.radians(1.0))  # across the planks
    truth = _planks(uv[hidden], angle)
    assert np.mean((st.at(uv[hidden]) - truth) ** 2) < 0.1 * np.var(truth)  # the hidden planks' own tones


def test_plane_stripes_find_none_in_a_texture_without_stripes():
    rng = np.random.default_rng(2)
    uv = rng.uniform(0, 120, (6000, 2))
    blobs = rng.normal(0, 0.2, (13, 13))  # a random 2D pattern of 10-texel cells: no direction repeats it
    rel = blobs[(uv[:, 1] // 10).astype(int), (uv[:, 0] // 10).astype(int)] + rng.normal(0, 0.05, len(uv))
    assert plane_stripes(uv, rel) is None


def test_stripes_at_is_zero_off_the_profile():
    st = Stripes(np.array([0.0, 1.0]), 10.0, np.array([0.1, -0.2, 0.3]), 0.5)
    got = st.at(np.array([[5.0, 10.5], [7.0, 11.9], [0.0, 12.0], [0.0, 9.9], [0.0, 13.0]]))
    assert np.allclose(got, [0.1, -0.2, 0.3, 0.0, 0.0])


def test_plane_stripes_need_samples_spread_along_the_stripes():
    uv = np.stack([np.zeros(400), np.arange(400) / 4.0], 1)  # one column: every sample at one spot along u
    rel = _planks(uv, 0.0)
    assert plane_stripes(uv[:100], rel[:100]) is None  # too few samples
    st = plane_stripes(uv, rel, min_r2=-1.0)  # the planks along u cannot be held out; another direction can
    assert st is None or abs(st.normal[1]) < 0.99


def _seams(uv, width=10.0, seam=0.8):
    """Planks of `width` texels across v, each its own tone, with a dark seam `seam` texels wide at each edge."""
    tone = np.random.default_rng(3).uniform(-0.2, 0.2, 400)
    t = uv[:, 1] / width
    edge = np.abs(t - np.round(t)) * width < seam / 2
    return tone[(np.floor(t) + 200).astype(int)] - 0.4 * edge


def test_plane_stripes_in_half_texel_rows_keep_a_seam_narrower_than_a_texel():
    rng = np.random.default_rng(4)
    uv = rng.uniform(0, 120, (40000, 2)) + np.array([0.0, 0.3])  # the seams fall off the one-texel rows' edges
    rel = _seams(uv) + rng.normal(0, 0.05, len(uv))
    hidden = np.linalg.norm(uv - 60.0, axis=1) < 20
    fine = plane_stripes(uv[~hidden], rel[~hidden], row=0.5)
    coarse = plane_stripes(uv[~hidden], rel[~hidden], row=1.0)
    assert fine is not None and coarse is not None and fine.row == 0.5 and coarse.row == 1.0
    assert abs(fine.normal[1]) > np.cos(np.radians(1.0))
    truth = _seams(uv[hidden])
    err = lambda st: np.mean((st.at(uv[hidden]) - truth) ** 2)  # noqa: E731
    assert err(fine) < 0.25 * np.var(truth) and err(fine) < 0.7 * err(coarse)
    assert fine.r2 > coarse.r2


def test_stripes_at_counts_rows_of_its_own_width():
    st = Stripes(np.array([0.0, 1.0]), 10.0, np.array([0.1, -0.2, 0.3]), 0.5, row=0.5)
    got = st.at(np.array([[0.0, 10.2], [0.0, 10.7], [0.0, 11.4], [0.0, 11.6], [0.0, 9.9]]))
    assert np.allclose(got, [0.1, -0.2, 0.3, 0.0, 0.0])


def test_groups_label_each_connected_group_of_cells_and_leave_the_rest():
    from semantic.edit import _groups

    cells = np.array([[0, 0, 0], [1, 1, 1], [1, 1, 1], [5, 5, 5], [6, 5, 5], [9, 9, 9], [2, 2, 2]])
    members = np.array([True, True, True, True, True, True, False])
    g = _groups(cells, members)
    assert g[6] == -1  # not a member
    assert g[0] == g[1] == g[2] and g[3] == g[4]  # 26-connected: diagonal neighbours join
    assert len({g[0], g[3], g[5]}) == 3  # three groups apart
    assert (_groups(cells, np.zeros(7, bool)) == -1).all()


def test_other_objects_are_sizeable_groups_not_the_objects_own_mislabelled_bits():
    from semantic.edit import other_objects

    rng = np.random.default_rng(5)
    chair = rng.uniform([1.0, 0.0, 0.0], [1.4, 0.4, 0.8], (400, 3))  # another object: one dense group
    leg = rng.uniform([0.0, 0.0, 0.0], [0.03, 0.03, 0.7], (12, 3))  # the table's leg, labelled chair too
    floor = rng.uniform([-1.0, -1.0, 0.0], [2.0, 2.0, 0.0], (300, 3))
    means = np.concatenate([chair, leg, floor])
    CHAIR, FLOOR = 4, 0
    labels = np.array([CHAIR] * 412 + [FLOOR] * 300)
    kept = np.ones(len(means), bool)
    every = other_objects(means, labels, kept, {FLOOR}, 0.1)
    assert every[:412].all() and not every[412:].any()  # no size asked: every chair-labelled one
    sized = other_objects(means, labels, kept, {FLOOR}, 0.1, min_count=20)
    assert sized[:400].all() and not sized[400:].any()  # the leg's few are repainted with the floor
    assert not other_objects(means, labels, ~kept, {FLOOR}, 0.1, 20).any()  # only what is kept


def test_joined_to_others_keeps_a_chairs_legs_the_field_called_floor_not_a_floater():
    from semantic.edit import joined_to_others

    rng = np.random.default_rng(7)
    seat = rng.uniform([1.0, 0.0, 0.4], [1.4, 0.4, 0.8], (400, 3))  # the chair beside the table's box
    legs = np.concatenate([np.c_[np.full(40, x), np.full(40, y), np.linspace(0.05, 0.4, 40)]
                           for x, y in [(1.0, 0.0), (1.0, 0.4), (1.4, 0.0), (1.4, 0.4)]])  # down to the floor
    floater = rng.uniform([0.3, 0.3, 0.2], [0.35, 0.35, 0.25], (20, 3))  # the table's, under its top
    table = rng.uniform([0.0, 0.0, 0.6], [0.9, 0.9, 0.7], (300, 3))  # dropped already
    means = np.concatenate([seat, legs, floater, table])
    CHAIR, FLOOR, TABLE = 4, 0, 3
    labels = np.array([CHAIR] * 400 + [FLOOR] * 160 + [FLOOR] * 20 + [TABLE] * 300)
    drop = np.zeros(len(means), bool)
    drop[580:] = True
    off = means[:, 2] > 0.02
    box = (np.array([0.0, 0.0, 0.0]), np.array([0.9, 0.9, 0.7]))
    got = joined_to_others(means, labels, drop, off, {FLOOR, TABLE}, 0.1, 20, box, 0.5)
    assert got[:560].all()  # the seat and all four legs: one group
    assert not got[560:].any()  # the floater joins nothing; the dropped table is not asked about
    # with no other object (the seat dropped too) nothing is kept
    drop2 = drop.copy()
    drop2[:400] = True
    assert not joined_to_others(means, labels, drop2, off, {FLOOR, TABLE}, 0.1, 20, box, 0.5).any()


def test_other_objects_must_reach_out_of_the_objects_box():
    from semantic.edit import other_objects

    rng = np.random.default_rng(6)
    chair = rng.uniform([0.8, 0.0, 0.0], [1.4, 0.4, 0.8], (400, 3))  # two thirds of it beside the table's box
    residue = rng.uniform([0.1, 0.1, 0.3], [0.5, 0.5, 0.6], (400, 3))  # left of the object, labelled chair
    means = np.concatenate([chair, residue])
    labels = np.full(len(means), 4)
    kept = np.ones(len(means), bool)
    box = (np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.7]))  # the object's
    got = other_objects(means, labels, kept, {0}, 0.1, 20, box, 0.5)
    assert got[:400].all() and not got[400:].any()
    assert other_objects(means, labels, kept, {0}, 0.1, 20, box, 0.0).all()  # no box asked: both


def test_box_residue_takes_a_frame_the_field_called_wall_beyond_the_cells():
    """`box_residue` (`residue_box`): in a bed's box, its frame along the foot that the field called
    wall, off the floor, goes; the floor's Gaussians in the box, a chair's inside it and the wall's
    outside it stay."""
    from semantic.edit import box_residue, off_surfaces

    WALL, CHAIR, BED = 1, 4, 5
    rng = np.random.default_rng(8)
    frame = np.c_[rng.uniform(1.0, 2.0, 40), rng.uniform(1.0, 1.05, 40), rng.uniform(0.1, 0.3, 40)]
    floor = np.c_[rng.uniform(1.0, 2.0, (60, 2)) + [0, 0.5], np.full(60, 0.001)]
    chair = rng.uniform([1.7, 1.0, 0.1], [2.0, 1.3, 0.5], (30, 3))
    wall = np.c_[rng.uniform(1.0, 2.0, 50), np.full(50, 3.0), rng.uniform(0.1, 2.0, 50)]
    means = np.concatenate([frame, floor, chair, wall])
    labels = np.r_[np.full(40, WALL), np.full(60, WALL), np.full(30, CHAIR), np.full(50, WALL)]
    lo, hi = np.array([1.0, 1.0, 0.0]), np.array([2.0, 2.9, 0.6])  # the bed's selected Gaussians' bounds
    off = off_surfaces(np.abs(means[:, 2])[None], 0.02, 1.5)  # the floor, z = 0 (the wall at y = 3 is no plane here)
    ok_label = np.isin(labels, [BED, WALL])
    taken = np.zeros(len(means), bool)
    got = box_residue(means, lo, hi, taken, off, ok_label)
    assert got[:40].all() and not got[40:].any(), (got[:40].sum(), np.flatnonzero(got[40:])[:10])
    taken[:20] = True  # what another rule took is not taken again
    assert box_residue(means, lo, hi, taken, off, ok_label).sum() == 20


def test_cell_residue_takes_a_headboard_the_field_called_wall_and_leaves_the_wall():
    from semantic.edit import EditOptions, cell_residue

    rng = np.random.default_rng(3)
    wall = np.c_[rng.uniform(0.0, 1.5, 600), rng.normal(3.0, 0.015, 600), rng.uniform(0.0, 1.2, 600)]
    headboard = np.c_[rng.uniform(0.1, 1.4, 200), rng.normal(2.875, 0.005, 200), rng.uniform(0.55, 1.05, 200)]
    mattress = rng.uniform([0.1, 1.0, 0.3], [1.4, 2.85, 0.55], (400, 3))  # selected
    means = np.concatenate([wall, headboard, mattress])
    WALL, BED = 1, 6
    labels = np.array([WALL] * 800 + [BED] * 400)  # the headboard's features said wall
    drop = np.zeros(len(means), bool)
    drop[800:] = True
    in_cells = np.ones(len(means), bool)  # all of it in the bed's cells
    ok_label = np.isin(labels, [WALL, BED])
    dist = np.abs(means @ np.array([0.0, 1.0, 0.0]) - 3.0)[None]  # to the wall's plane, y = 3
    tol = 0.07  # 1 % of a 7 m room
    got = cell_residue(dist, tol, EditOptions().residue_off, in_cells, drop, ok_label)
    assert got[600:800].all()  # the headboard, 12.5 cm in front of the wall, goes with the bed
    assert not got[:600].any() and not got[800:].any()  # the wall stays; the dropped are not asked about
    # 14 cm (session 19's 2.0 tolerances) took the headboard for the wall it stands against
    assert not cell_residue(dist, tol, 2.0, in_cells, drop, ok_label)[600:800].any()
    # outside the object's cells nothing is residue
    assert not cell_residue(dist, tol, EditOptions().residue_off, np.zeros_like(in_cells), drop, ok_label).any()


def test_cluster_bridges_keep_a_part_beyond_a_gap_of_the_objects_own_faint_gaussians_not_a_floater():
    from semantic.edit import _largest_cluster

    # a bed along x in cells 0..9, its foot in cells 12..13; cells 10..11 hold the bed's side, too
    # faint for the selection rules but labelled bed by the field; a floater at cell 20, its gap
    # (cells 15..19) labelled wall
    cells = np.array([[x, 0, 0] for x in range(10)] + [[12, 0, 0], [13, 0, 0]] + [[10, 0, 0], [11, 0, 0]]
                     + [[20, 0, 0]] + [[x, 0, 0] for x in range(15, 20)])
    selected = np.array([True] * 12 + [False] * 2 + [True] + [False] * 5)
    labelled = np.array([True] * 14 + [True] + [False] * 5)  # the floater itself is labelled bed too
    plain = _largest_cluster(cells, selected)
    assert plain[:10].all() and not plain[10:12].any()  # without bridges the foot is a stray
    bridged = _largest_cluster(cells, selected, labelled & ~selected)
    assert bridged[:12].all()  # the foot is kept, joined through the bed's faint side
    assert not bridged[12:14].any()  # the bridges are not selected
    assert not bridged[14]  # the floater beyond the wall-labelled gap stays dropped


def test_bridged_on_surfaces_keeps_the_floor_under_a_table_and_takes_a_leg_above_it():
    from semantic.edit import bridged_on_surfaces

    z = np.array([0.002, 0.30, 0.001, 0.45])  # heights over the floor z = 0
    bridged = np.array([True, True, False, False])  # a floor Gaussian and a leg's, joined through bridges
    dist = np.stack([np.abs(z), np.abs(z - 3.0)])  # the floor and the ceiling, plane tolerance 0.01
    stay = bridged_on_surfaces(bridged, dist, 0.01, 1.5)
    assert stay.tolist() == [True, False, False, False]  # only what was bridged, and only on a plane
