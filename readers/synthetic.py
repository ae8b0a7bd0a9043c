"""The synthetic room: a seeded procedural living/bed room ray-cast with open3d.

Everything is a function of the seed: the furniture layout (jittered positions, sizes and
colours), the procedural textures and the camera path. Textures are computed from the 3D hit
point, so a surface looks the same from every view (SfM can match it); shading is Lambertian
from one fixed point light under the ceiling plus ambient, with ray-cast shadows, all
view-independent. Depth is the exact z-depth of the pixel-centre ray; labels are the class of the
part hit by it.

With `layout: family` the seed also varies the room's size, which furniture it holds (and how
many chairs and plants), each piece's size, the mirroring of the plan, the surface patterns and the
camera path (`FamilyPlan`); `layout: fixed` (the default, the demo) is the one room above, where the
seed only jitters positions and colours. `SPLITS` divides the family's seeds once into validation
scenes (the only ones any default may be chosen on) and test scenes (reported, never tuned on).
`novel_views` > 0 renders that many extra views on a second, held-out camera path (higher, tighter,
looking elsewhere) after the main path's views.

World frame: z up, metres, floor at z = 0, the room centred on the origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar
from typing import Callable, Iterable, Sequence

# open3d is imported inside the functions that need it: a cached `econsg run` never pays for it
import numpy as np

from pipeline.stage import StageError
from readers.common import Scene, intrinsics, no_progress

CLASS_NAMES = ("floor", "wall", "ceiling", "table", "chair", "sofa", "bed", "shelf", "lamp",
               "cabinet", "plant", "television")
"""Natural words a text encoder understands; a label is an index into this tuple."""

ROOM_HALF_X = 3.5
ROOM_HALF_Y = 3.0
ROOM_HEIGHT = 2.6
LIGHT_POS = np.array([0.3, -0.2, 2.0])


SPLITS = {"validation": tuple(range(100, 112)), "test": tuple(range(1, 13))}
"""Seeds of `layout: family` scenes, split once: defaults may be chosen on validation scenes only;
test scenes are reported and never tuned on. The demo (`layout: fixed`, seed 0) counts as a test
scene too; the fixed room with a validation seed (100–111: the demo's furniture with other jitters,
colours and camera path) is a validation room of the demo's config."""

LAYOUTS = ("fixed", "family")


def split_of(seed: int, layout: str = "family") -> str:
    """'validation', 'test' or 'unsplit' for a scene seed."""
    if layout == "fixed":
        if seed == 0:
            return "test"
        return "validation" if seed in SPLITS["validation"] else "unsplit"
    for name, seeds in SPLITS.items():
        if seed in seeds:
            return name
    return "unsplit"


@dataclass(frozen=True)
class RoomOptions:
    """The built-in room (`scene.format: synthetic`): what is rendered, and from where."""

    seed: int = 0
    """Seed of the room layout, colours, textures and camera path."""
    width: int = 160
    """Image width in pixels (before downscale)."""
    height: int = 120
    """Image height in pixels (before downscale)."""
    num_views: int = 48
    """Views on the camera path around the room."""
    fov_deg: float = 75.0
    """Horizontal field of view in degrees."""
    ceiling: bool = True
    """Close the room with a ceiling."""
    supersample: int = 2
    """Sub-samples per pixel side for anti-aliased edges (depth and labels stay exact)."""
    layout: str = "fixed"
    """'fixed' (the demo's room; the seed jitters it) or 'family' (the seed varies layout, furniture
    set, sizes, patterns and camera path; readers/synthetic.py SPLITS says which seeds are
    validation and which test scenes)."""
    novel_views: int = 0
    """> 0 renders this many test views on a second, held-out camera path; they are then the test views
    and `test_every` is ignored (0: test views are every test_every-th of the one path)."""

    # checked when a config loads (pipeline/config.py: scene.synthetic.*)
    RANGES: ClassVar[dict] = {
        "seed": {"range": (0, None, False, False)}, "width": {"range": (8, 8192, False, False)},
        "height": {"range": (8, 8192, False, False)}, "num_views": {"range": (1, 100_000, False, False)},
        "fov_deg": {"range": (10, 150, False, False)}, "supersample": {"range": (1, 8, False, False)},
        "layout": {"choices": ("fixed", "family")}, "novel_views": {"range": (0, 100_000, False, False)},
    }


@dataclass(frozen=True)
class FamilyPlan:
    """What `layout: family` draws from the seed (identity for `layout: fixed`)."""

    scale_x: float = 1.0
    scale_y: float = 1.0
    mirror_x: bool = False
    mirror_y: bool = False
    include: tuple[str, ...] = ("bed", "sofa", "table", "shelf", "cabinet", "lamp", "plants")
    chairs: int = 2
    plants: int = 2
    piece_scale: tuple[float, ...] = ()  # per included piece, in build order
    tint: float = 1.0
    swap_patterns: bool = False
    cam_radius: float = 1.0
    cam_height: float = 1.4
    cam_target: float = 0.6
    cam_direction: int = 1

    @staticmethod
    def draw(seed: int, layout: str) -> "FamilyPlan":
        if layout not in LAYOUTS:
            raise StageError(f"scene.synthetic.layout: expected one of {LAYOUTS}, got {layout!r}")
        if layout == "fixed":
            return FamilyPlan()
        rng = np.random.default_rng([int(seed), 31337])
        optional = ["bed", "sofa", "shelf", "cabinet", "lamp", "plants"]
        keep = [n for n in optional if rng.random() < 0.75]
        while len(keep) < 3:  # at least three of the wall pieces
            extra = [n for n in optional if n not in keep]
            keep.append(extra[int(rng.integers(len(extra)))])
        include = tuple(["table"] + keep)
        return FamilyPlan(
            scale_x=float(rng.uniform(0.88, 1.12)), scale_y=float(rng.uniform(0.88, 1.12)),
            mirror_x=bool(rng.random() < 0.5), mirror_y=bool(rng.random() < 0.5), include=include,
            chairs=int(rng.integers(1, 5)), plants=int(rng.integers(1, 4)),
            piece_scale=tuple(float(x) for x in rng.uniform(0.8, 1.2, 16)), tint=float(rng.uniform(1.5, 3.0)),
            swap_patterns=True, cam_radius=float(rng.uniform(0.85, 1.05)), cam_height=float(rng.uniform(1.2, 1.6)),
            cam_target=float(rng.uniform(0.4, 0.8)), cam_direction=int(rng.choice([-1, 1])))


@dataclass
class Part:
    """One primitive of the room: its triangles, its class and how it is textured."""

    vertices: np.ndarray  # [V, 3] float32
    triangles: np.ndarray  # [T, 3] uint32
    cls: int
    color: np.ndarray  # [3] base albedo 0..1
    pattern: str
    seed: int


SWAPPABLE = ("wood", "paint", "fabric", "metal")


class _Builder:
    def __init__(self, rng: np.random.Generator, plan: "FamilyPlan | None" = None):
        self.rng = rng
        self.plan = plan or FamilyPlan()
        self.parts: list[Part] = []
        self.prng = np.random.default_rng(int(rng.integers(1 << 30))) if self.plan.swap_patterns else None

    def _add(self, mesh: "o3d.geometry.TriangleMesh", cls: str, color, pattern: str) -> None:
        if self.prng is not None and pattern in SWAPPABLE and self.prng.random() < 0.3:
            pattern = SWAPPABLE[int(self.prng.integers(len(SWAPPABLE)))]
        self.parts.append(Part(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.uint32),
                               CLASS_NAMES.index(cls), np.clip(np.asarray(color, np.float64), 0, 1), pattern,
                               int(self.rng.integers(1 << 30))))

    def box(self, lo, hi, cls: str, color, pattern: str) -> None:
        import open3d as o3d

        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        size = hi - lo
        mesh = o3d.geometry.TriangleMesh.create_box(*size).translate(lo)
        self._add(mesh, cls, color, pattern)

    def cylinder(self, center_xy, z0: float, z1: float, radius: float, cls: str, color, pattern: str) -> None:
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=z1 - z0, resolution=28, split=1)
        self._add(mesh.translate((center_xy[0], center_xy[1], (z0 + z1) / 2)), cls, color, pattern)

    def sphere(self, center, radius: float, cls: str, color, pattern: str) -> None:
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=16).translate(center)
        self._add(mesh, cls, color, pattern)

    def jitter(self, scale: float) -> float:
        return float(self.rng.uniform(-scale, scale))

    def tint(self, rgb, amount: float = 0.08) -> np.ndarray:
        amount = amount * self.plan.tint
        return np.clip(np.asarray(rgb, float) + self.rng.uniform(-amount, amount, 3), 0.03, 0.97)

    def piece(self, start: int, index: int, X: float, Y: float) -> None:
        """Scale the parts from `start` on about their footprint's centre (family), kept inside the room."""
        if not self.plan.piece_scale or start >= len(self.parts):
            return
        f = self.plan.piece_scale[index % len(self.plan.piece_scale)]
        group = self.parts[start:]
        allv = np.concatenate([p.vertices for p in group])
        c = np.array([(allv[:, 0].min() + allv[:, 0].max()) / 2, (allv[:, 1].min() + allv[:, 1].max()) / 2, 0.0])
        scale = np.array([f, f, 0.5 + 0.5 * f])
        lo = (allv - c) * scale + c
        shift = np.zeros(3)
        for ax, half in ((0, X - 0.02), (1, Y - 0.02)):
            if lo[:, ax].min() < -half:
                shift[ax] = -half - lo[:, ax].min()
            elif lo[:, ax].max() > half:
                shift[ax] = half - lo[:, ax].max()
        for p in group:
            p.vertices = (((p.vertices - c) * scale + c) + shift).astype(np.float32)


def build_room(seed: int = 0, ceiling: bool = True, layout: str = "fixed") -> list[Part]:
    """The room's primitives, laid out so a camera circling the centre never enters an object."""
    plan = FamilyPlan.draw(seed, layout)
    rng = np.random.default_rng(seed)
    b = _Builder(rng, plan)
    X, Y, H, T = ROOM_HALF_X * plan.scale_x, ROOM_HALF_Y * plan.scale_y, ROOM_HEIGHT, 0.1
    inc = set(plan.include)
    piece = iter(range(100))

    b.box((-X - T, -Y - T, -T), (X + T, Y + T, 0), "floor", b.tint((0.62, 0.42, 0.25)), "wood")
    wall = b.tint((0.80, 0.76, 0.66), 0.06)
    b.box((-X - T, -Y - T, 0), (-X, Y + T, H), "wall", wall, "wallpaper")
    b.box((X, -Y - T, 0), (X + T, Y + T, H), "wall", b.tint(wall, 0.04), "wallpaper")
    b.box((-X, -Y - T, 0), (X, -Y, H), "wall", b.tint((0.62, 0.72, 0.78), 0.06), "wallpaper")
    b.box((-X, Y, 0), (X, Y + T, H), "wall", b.tint(wall, 0.04), "wallpaper")

    # bed in the (+x, +y) corner, head against the +y wall
    if 'bed' in inc:
        start = len(b.parts)
        bx0, bx1 = 1.95 + b.jitter(0.05), 3.4
        by0, by1 = 0.95 + b.jitter(0.05), Y - 0.03
        wood = b.tint((0.45, 0.28, 0.16))
        b.box((bx0, by0, 0), (bx1, by1, 0.32), "bed", wood, "wood")
        b.box((bx0 + 0.04, by0 + 0.04, 0.32), (bx1 - 0.04, by1 - 0.1, 0.54), "bed", b.tint((0.35, 0.45, 0.75)), "fabric")
        b.box((bx0, by1 - 0.1, 0), (bx1, by1, 1.05), "bed", wood, "wood")
        b.box((bx0 + 0.15, by1 - 0.55, 0.54), (bx1 - 0.15, by1 - 0.15, 0.68), "bed", b.tint((0.92, 0.9, 0.85)), "fabric")
        b.piece(start, next(piece), X, Y)

    # sofa against the -x wall
    if 'sofa' in inc:
        start = len(b.parts)
        sy = 0.2 + b.jitter(0.15)
        red = b.tint((0.72, 0.18, 0.16))
        b.box((-X + 0.05, sy - 1.0, 0), (-X + 0.95, sy + 1.0, 0.42), "sofa", red, "fabric")
        b.box((-X + 0.05, sy - 1.0, 0.42), (-X + 0.3, sy + 1.0, 0.92), "sofa", red, "fabric")
        for y0 in (sy - 1.0, sy + 0.8):
            b.box((-X + 0.05, y0, 0.42), (-X + 0.95, y0 + 0.2, 0.65), "sofa", b.tint(red, 0.04), "fabric")
        for y0 in (sy - 0.78, sy + 0.02):
            b.box((-X + 0.32, y0, 0.42), (-X + 0.92, y0 + 0.76, 0.5), "sofa", b.tint((0.8, 0.5, 0.2)), "fabric")
        b.piece(start, next(piece), X, Y)

    # table in the middle with two chairs
    if 'table' in inc:
        start = len(b.parts)
        tx, ty = b.jitter(0.1), b.jitter(0.1)
        tw, td = 0.6 + b.jitter(0.05), 0.4 + b.jitter(0.03)
        top = b.tint((0.55, 0.35, 0.2))
        b.box((tx - tw, ty - td, 0.72), (tx + tw, ty + td, 0.77), "table", top, "wood")
        for sx_, sy_ in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
            b.cylinder((tx + sx_ * (tw - 0.07), ty + sy_ * (td - 0.07)), 0.0, 0.72, 0.035, "table", b.tint(top, 0.03), "wood")
        chair_colors = (b.tint((0.25, 0.6, 0.3)), b.tint((0.9, 0.75, 0.2)))
        shifts = (0.0, 0.0) if plan.chairs <= 2 else (-0.3, -0.3, 0.3, 0.3)
        for side, color, shift in zip((-1, 1, -1, 1)[:max(plan.chairs, 1)], chair_colors * 2, shifts):
            cy = ty + side * (td + 0.35)
            cx = tx + shift + b.jitter(0.2 if plan.chairs <= 2 else 0.05)
            b.box((cx - 0.22, cy - 0.22, 0.43), (cx + 0.22, cy + 0.22, 0.48), "chair", color, "paint")
            for lx, ly in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
                b.box((cx + lx * 0.19 - 0.025, cy + ly * 0.19 - 0.025, 0), (cx + lx * 0.19 + 0.025, cy + ly * 0.19 + 0.025, 0.43),
                      "chair", b.tint(color, 0.04), "paint")
            by = cy + side * 0.19
            b.box((cx - 0.22, by - 0.03, 0.48), (cx + 0.22, by + 0.03, 0.95), "chair", color, "paint")
        b.piece(start, next(piece), X, Y)

    # bookshelf against the -y wall, with books
    if 'shelf' in inc:
        start = len(b.parts)
        shx0 = -2.9 + b.jitter(0.1)
        shx1, shd, shh = shx0 + 1.2, 0.38, 1.9
        sw = b.tint((0.35, 0.22, 0.12))
        b.box((shx0, -Y, 0), (shx0 + 0.04, -Y + shd, shh), "shelf", sw, "wood")
        b.box((shx1 - 0.04, -Y, 0), (shx1, -Y + shd, shh), "shelf", sw, "wood")
        b.box((shx0, -Y, 0), (shx1, -Y + 0.02, shh), "shelf", b.tint(sw, 0.03), "wood")
        levels = np.linspace(0.05, shh - 0.03, 5)
        for z in levels:
            b.box((shx0, -Y, z - 0.03), (shx1, -Y + shd, z), "shelf", sw, "wood")
        for z0, z1 in zip(levels[:-1], levels[1:]):
            x = shx0 + 0.06
            while x < shx1 - 0.12:
                w = float(rng.uniform(0.03, 0.08))
                h = float(rng.uniform(0.55, 0.9)) * (z1 - z0 - 0.03)
                b.box((x, -Y + 0.04, z0), (x + w, -Y + shd - 0.04 - float(rng.uniform(0, 0.08)), z0 + h), "shelf",
                      rng.uniform(0.1, 0.9, 3), "paint")
                x += w + float(rng.uniform(0.0, 0.03))
        b.piece(start, next(piece), X, Y)

    # cabinet with drawers against the +x wall, a television on it
    if 'cabinet' in inc:
        start = len(b.parts)
        cy0 = -2.1 + b.jitter(0.1)
        cy1 = cy0 + 1.3
        cab = b.tint((0.85, 0.85, 0.82))
        b.box((X - 0.5, cy0, 0), (X - 0.02, cy1, 0.85), "cabinet", cab, "paint")
        for z0 in (0.08, 0.34, 0.6):
            for y0, y1 in ((cy0 + 0.05, (cy0 + cy1) / 2 - 0.02), ((cy0 + cy1) / 2 + 0.02, cy1 - 0.05)):
                b.box((X - 0.53, y0, z0), (X - 0.5, y1, z0 + 0.22), "cabinet", b.tint((0.3, 0.45, 0.6)), "paint")
                b.box((X - 0.56, (y0 + y1) / 2 - 0.08, z0 + 0.09), (X - 0.53, (y0 + y1) / 2 + 0.08, z0 + 0.13), "cabinet",
                      (0.75, 0.65, 0.3), "metal")
        tvy = (cy0 + cy1) / 2
        b.box((X - 0.3, tvy - 0.15, 0.85), (X - 0.15, tvy + 0.15, 0.9), "television", (0.12, 0.12, 0.14), "metal")
        b.box((X - 0.25, tvy - 0.03, 0.9), (X - 0.2, tvy + 0.03, 1.05), "television", (0.12, 0.12, 0.14), "metal")
        b.box((X - 0.3, tvy - 0.55, 1.05), (X - 0.24, tvy + 0.55, 1.68), "television", (0.1, 0.1, 0.12), "screen")
        b.piece(start, next(piece), X, Y)

    # floor lamp in the (-x, +y) corner
    if 'lamp' in inc:
        start = len(b.parts)
        lx, ly = -X + 0.45 + b.jitter(0.05), Y - 0.45 + b.jitter(0.05)
        metal = b.tint((0.2, 0.2, 0.22), 0.03)
        b.cylinder((lx, ly), 0.0, 0.04, 0.2, "lamp", metal, "metal")
        b.cylinder((lx, ly), 0.04, 1.45, 0.025, "lamp", metal, "metal")
        b.cylinder((lx, ly), 1.4, 1.75, 0.24, "lamp", b.tint((0.95, 0.85, 0.55)), "fabric")
        b.piece(start, next(piece), X, Y)

    # plants: one in the (+x, -y) corner, one against the +y wall
    if 'plants' in inc:
        start = len(b.parts)
        spots = ((X - 0.45, -Y + 0.45), (-0.9 + b.jitter(0.2), Y - 0.4), (0.9, -Y + 0.4))
        for px, py in spots[:plan.plants]:
            b.cylinder((px, py), 0.0, 0.42, 0.2, "plant", b.tint((0.7, 0.35, 0.2)), "paint")
            for _ in range(7):
                off = rng.normal(0, 0.13, 3)
                b.sphere((px + off[0], py + off[1], 0.78 + abs(off[2]) * 2.0), float(rng.uniform(0.14, 0.22)), "plant",
                         b.tint((0.18, 0.5, 0.18), 0.07), "leaf")
        b.piece(start, next(piece), X, Y)

    if ceiling:  # last, so the flag leaves the rest of the layout unchanged
        b.box((-X - T, -Y - T, H), (X + T, Y + T, H + T), "ceiling", b.tint((0.93, 0.93, 0.90), 0.03), "plaster")
    if plan.mirror_x or plan.mirror_y:
        flip = np.array([-1.0 if plan.mirror_x else 1.0, -1.0 if plan.mirror_y else 1.0, 1.0], np.float32)
        for part in b.parts:
            part.vertices = part.vertices * flip
    return b.parts


# ---------------------------------------------------------------------------------------------
# procedural textures: functions of the 3D point, so every view sees the same surface colour

_LATTICE = 4096
_PERM = np.random.default_rng(20250101).permutation(_LATTICE).astype(np.int64)
_VALUES = np.random.default_rng(20250102).random((_LATTICE, 3)).astype(np.float32)


def _lattice_values(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
    """Random values [M, 3] at integer lattice points (a Perlin-style permutation hash: table
    look-ups, far cheaper than integer mixing, period 4096 cells per axis)."""
    m = _LATTICE - 1
    return _VALUES[_PERM[(_PERM[(_PERM[ix & m] + iy) & m] + iz) & m]]


def value_noise(p: np.ndarray, scale, seed) -> np.ndarray:
    """Smooth 3D value noise [M, 3] in [0, 1] (three independent channels) with features of
    `scale` metres; `scale` and `seed` are scalars or per-point arrays [M]."""
    q = (p / np.reshape(scale, (-1, 1))).astype(np.float32)  # [M, 3]
    i = np.floor(q)
    f = q - i
    f = f * f * (3 - 2 * f)
    i = i.astype(np.int64) + (np.reshape(seed, (-1, 1)) * np.array([[7919, 104729, 1299709]]))
    out = np.zeros((len(p), 3), np.float32)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                out += (wx * wy * wz)[:, None] * _lattice_values(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz)
    return out


def fbm(p: np.ndarray, scale, seed, octaves: int = 3) -> np.ndarray:
    """Fractal sum [M, 3] of value noise octaves, normalised to [0, 1]."""
    total, norm, amp = np.zeros((len(p), 3)), 0.0, 1.0
    for k in range(octaves):
        total += amp * value_noise(p, np.asarray(scale) / 2 ** k, np.asarray(seed) + 101 * k)
        norm += amp
        amp *= 0.55
    return total / norm


PATTERN_SCALE = {"wood": 0.25, "wallpaper": 0.35, "plaster": 0.2, "fabric": 0.12, "leaf": 0.05,
                 "screen": 0.15, "metal": 0.1, "paint": 0.1}
"""Size in metres of each pattern's coarse noise."""


def texture(p: np.ndarray, parts: list[Part], ids: np.ndarray) -> np.ndarray:
    """Albedo [M, 3] at hit points p [M, 3] of parts ids [M]; every noise field is evaluated once
    over all points with per-point seeds and scales, then each pattern mixes them."""
    seeds = np.array([pt.seed % 100003 for pt in parts])[ids]
    base = np.array([pt.color for pt in parts], np.float32)[ids]  # [M, 3]
    names = list(PATTERN_SCALE)
    pattern = np.array([names.index(pt.pattern) for pt in parts])[ids]
    scale = np.array([PATTERN_SCALE[pt.pattern] for pt in parts], np.float32)[ids]
    # colour detail at ~15 cm (about 5 px at 3 m in the demo): rich for SIFT, yet not a sub-pixel
    # speckle that no splatting fit at this resolution could reproduce
    chroma = value_noise(p, 0.15, seeds + 7) - 0.5  # [M, 3]: colour detail, its mean luminance detail
    coarse = fbm(p, scale, seeds + 13, 2)  # [M, 3]
    f, c = 0.5 + chroma.mean(1) * 1.6, coarse[:, 0]
    lum = 0.65 + 0.45 * c
    chroma_amp = np.full(len(p), 0.12)
    out = np.empty((len(p), 3))

    sel = pattern == names.index("wood")
    if sel.any():
        # planks 16 cm wide along x, each its own tone, with grain and dark seams between them
        q = p[sel]
        plank = np.floor(q[:, 1] / 0.16).astype(np.int64)
        tone = 0.75 + 0.5 * _lattice_values(plank + seeds[sel], plank * 0 + 17, plank * 0 + 29)[:, 0]
        grain = 0.5 + 0.5 * np.sin(q[:, 0] * 45 + 9 * c[sel])
        seam = np.abs(q[:, 1] / 0.16 - np.round(q[:, 1] / 0.16)) < 0.05
        lum[sel] = tone * (0.7 + 0.2 * grain + 0.25 * f[sel]) * np.where(seam, 0.6, 1.0)
    sel = pattern == names.index("wallpaper")
    if sel.any():
        q = p[sel]
        u = q[:, 0] + q[:, 1]  # along the wall, whichever wall it is
        motif = (np.sin(u * 22) * np.sin(q[:, 2] * 22) > 0.55).astype(float)
        stripe = 0.5 + 0.5 * np.sin(u * 6.0)
        lum[sel] = 0.72 + 0.12 * stripe + 0.22 * c[sel] + 0.12 * f[sel] - 0.25 * motif
        chroma_amp[sel] = 0.14
    sel = pattern == names.index("plaster")
    lum[sel], chroma_amp[sel] = 0.8 + 0.25 * c[sel], 0.05
    sel = pattern == names.index("fabric")
    if sel.any():
        q = p[sel]
        weave = 0.5 + 0.5 * np.sin(q[:, 0] * 40) * np.sin(q[:, 1] * 40 + q[:, 2] * 40)
        lum[sel] = 0.6 + 0.15 * weave + 0.45 * c[sel]
    sel = pattern == names.index("leaf")
    lum[sel], chroma_amp[sel] = 0.4 + 0.9 * c[sel], 0.15
    sel = pattern == names.index("metal")
    lum[sel], chroma_amp[sel] = 0.8 + 0.4 * f[sel], 0.05
    out[:] = base * lum[:, None] + chroma_amp[:, None] * chroma
    sel = pattern == names.index("screen")
    # a picture on the screen: coloured blobs, so the television is not a featureless slab
    out[sel] = 0.1 + 0.8 * coarse[sel] ** 1.5
    return out


# ---------------------------------------------------------------------------------------------
# cameras and rendering

def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world looking from eye at target with world z up."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, forward, eye
    return c2w


def camera_path(num_views: int, seed: int = 0, layout: str = "fixed", novel: bool = False) -> np.ndarray:
    """c2w [N, 4, 4]: cameras on an ellipse inside the free floor space, each looking across the
    room past its centre, so every view holds the far wall's furniture. `novel`: the held-out path
    (0.3 m higher, 0.75 of the radius, its own phase and gaze), for novel views off the training one."""
    plan = FamilyPlan.draw(seed, layout)
    rng = np.random.default_rng(seed + 7919 + (104729 if novel else 0))
    phase = float(rng.uniform(0, 2 * np.pi))
    r = plan.cam_radius * (0.75 if novel else 1.0)
    sx, sy = r * plan.scale_x, r * plan.scale_y
    height = plan.cam_height + (0.3 if novel else 0.0)
    gaze = plan.cam_target * (0.5 if novel else 1.0)
    out = np.zeros((num_views, 4, 4))
    for i in range(num_views):
        theta = phase + plan.cam_direction * 2 * np.pi * i / num_views
        eye = np.array([1.7 * sx * np.cos(theta), 1.35 * sy * np.sin(theta), height + 0.12 * np.sin(2 * theta + 1.0)])
        target = np.array([-gaze * eye[0], -gaze * eye[1], 0.85]) + rng.normal(0, 0.15, 3)
        out[i] = look_at(eye, target)
    return out


def _scene(parts: list[Part]) -> "o3d.t.geometry.RaycastingScene":
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for k, part in enumerate(parts):
        gid = scene.add_triangles(o3d.core.Tensor(part.vertices), o3d.core.Tensor(part.triangles))
        if gid != k:
            raise RuntimeError("open3d returned geometry ids out of order")
    return scene


def _cast(scene, c2w: np.ndarray, K: np.ndarray, uv: np.ndarray) -> dict[str, np.ndarray]:
    import open3d as o3d

    """Cast camera rays through image points uv [M, 2]; the direction has unit z in the camera,
    so t_hit is the z-depth."""
    d_cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], 1)
    d = d_cam @ c2w[:3, :3].T
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    rays = o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32))
    hit = scene.cast_rays(rays)
    return {"t": hit["t_hit"].numpy().astype(np.float64), "id": hit["geometry_ids"].numpy().astype(np.int64),
            "n": hit["primitive_normals"].numpy().astype(np.float64), "o": o, "d": d}


def _shade(scene, parts: list[Part], hit: dict[str, np.ndarray]) -> np.ndarray:
    import open3d as o3d

    """Albedo x (ambient + Lambert from the point light, shadowed)."""
    n_rays = len(hit["t"])
    rgb = np.zeros((n_rays, 3))
    ok = np.isfinite(hit["t"])
    p = hit["o"][ok] + hit["t"][ok, None] * hit["d"][ok]
    ids = hit["id"][ok]
    albedo = texture(p, parts, ids)
    n = hit["n"][ok]
    n = np.where((np.sum(n * hit["d"][ok], 1) > 0)[:, None], -n, n)  # face the camera
    to_light = LIGHT_POS - p
    dist = np.linalg.norm(to_light, axis=1, keepdims=True)
    l_dir = to_light / dist
    lambert = np.clip(np.sum(n * l_dir, 1), 0, None)
    # unnormalised direction to the light: t in [0, 1) spans exactly the segment to it
    shadow_rays = np.concatenate([p + 1e-3 * n, to_light], 1).astype(np.float32)
    blocked = scene.test_occlusions(o3d.core.Tensor(shadow_rays), tnear=0.0, tfar=0.995).numpy()
    light = 0.38 + 0.85 * lambert * np.where(blocked, 0.35, 1.0)
    rgb[ok] = np.clip(albedo, 0, 1) * light[:, None]
    return np.clip(rgb, 0, 1)


def _subset(hit: dict[str, np.ndarray], keep: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[keep] for k, v in hit.items()}


def render_view(scene, parts: list[Part], K: np.ndarray, c2w: np.ndarray, width: int, height: int,
                supersample: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image [H, W, 3] u8, z-depth [H, W] f32 metres, labels [H, W] i16) of one view.

    Depth and labels come from the pixel-centre ray. Colour is the centre sample, except at
    pixels whose ss x ss sub-samples hit more than one part: those are shaded per sub-sample and
    averaged (anti-aliased edges at a fraction of the cost of shading every sub-sample).
    """
    n_pix = width * height
    uc, vc = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    centre = _cast(scene, c2w, K, np.stack([uc.ravel(), vc.ravel()], 1))
    colour = _shade(scene, parts, centre)  # [H*W, 3]

    ss = max(1, int(supersample))
    if ss > 1:
        sub = (np.arange(ss) + 0.5) / ss - 0.5
        du, dv = np.meshgrid(sub, sub)
        uv = np.stack([uc.ravel()[:, None] + du.ravel()[None], vc.ravel()[:, None] + dv.ravel()[None]], -1)  # [H*W, ss*ss, 2]
        subs = _cast(scene, c2w, K, uv.reshape(-1, 2))
        sub_id = np.where(np.isfinite(subs["t"]), subs["id"], -1).reshape(n_pix, ss * ss)
        centre_id = np.where(np.isfinite(centre["t"]), centre["id"], -1)
        edge = np.any(sub_id != centre_id[:, None], axis=1)  # [H*W]
        if edge.any():
            keep = np.repeat(edge, ss * ss)
            colour[edge] = _shade(scene, parts, _subset(subs, keep)).reshape(-1, ss * ss, 3).mean(1)
    image = np.clip(np.round(255 * colour.reshape(height, width, 3) ** (1 / 1.15)), 0, 255).astype(np.uint8)

    depth = np.where(np.isfinite(centre["t"]), centre["t"], np.nan).reshape(height, width).astype(np.float32)
    cls = np.array([p.cls for p in parts] + [-1], np.int16)
    gid = np.where(np.isfinite(centre["t"]), centre["id"], len(parts))
    labels = cls[np.clip(gid, 0, len(parts))].reshape(height, width)
    return image, depth, labels


def generate(options: RoomOptions, progress: Callable[..., Iterable] = no_progress,
             views: Sequence[int] | None = None, omit_classes: Sequence[str] = ()) -> Scene:
    """Render the synthetic scene: the views of the camera path listed in `views` (all by default).

    `omit_classes` leaves every part of those classes out at render time, the layout of the rest
    unchanged (ground truth for object removal: the room without the sofa, shadows included);
    labels still index CLASS_NAMES."""
    if options.width < 8 or options.height < 8:
        raise StageError(f"scene.synthetic.width/height: expected at least 8x8 pixels, got {options.width}x{options.height}")
    if options.num_views < 1:
        raise StageError(f"scene.synthetic.num_views: expected at least 1 view, got {options.num_views}")
    if not 10.0 <= options.fov_deg <= 150.0:
        raise StageError(f"scene.synthetic.fov_deg: expected a horizontal field of view in [10, 150] degrees, got {options.fov_deg}")
    if options.seed < 0:
        raise StageError(f"scene.synthetic.seed: expected a non-negative integer, got {options.seed}")
    if not 1 <= options.supersample <= 8:
        raise StageError(f"scene.synthetic.supersample: expected 1..8 sub-samples per pixel side, got {options.supersample}")
    if options.novel_views < 0:
        raise StageError(f"scene.synthetic.novel_views: expected 0 or a positive count, got {options.novel_views}")
    total = options.num_views + options.novel_views
    views = list(range(total)) if views is None else [int(v) for v in views]
    unknown = sorted(set(omit_classes) - set(CLASS_NAMES))
    if unknown:
        raise StageError(f"omit_classes: unknown class {unknown[0]!r}; expected some of {', '.join(CLASS_NAMES)}")
    parts = [p for p in build_room(options.seed, options.ceiling, options.layout) if CLASS_NAMES[p.cls] not in omit_classes]
    scene = _scene(parts)
    w, h = options.width, options.height
    fx = (w / 2) / np.tan(np.radians(options.fov_deg) / 2)
    K = intrinsics(fx, fx, (w - 1) / 2, (h - 1) / 2)
    paths = [camera_path(options.num_views, options.seed, options.layout)]
    if options.novel_views:
        paths.append(camera_path(options.novel_views, options.seed, options.layout, novel=True))
    c2w = np.concatenate(paths)[views]
    images, depths, labels = [], [], []
    for i in progress(range(len(views)), total=len(views), desc="render room", unit="view"):
        img, dep, lab = render_view(scene, parts, K, c2w[i], w, h, options.supersample)
        images.append(img)
        depths.append(dep)
        labels.append(lab)
    return Scene(images=np.stack(images), K=np.repeat(K[None], len(views), 0), c2w=c2w,
                 depth=np.stack(depths), labels=np.stack(labels), class_names=list(CLASS_NAMES),
                 frame_names=[f"view{v:03d}" if v < options.num_views else f"novel{v - options.num_views:03d}"
                              for v in views])
