"""Procedural driving scenes and an exact, vectorised ray caster.

Public: :class:`Primitives`, :class:`Hits`, :class:`World`, :func:`build_world`, :func:`add_primitive`,
:func:`remove_object`, :func:`cast_rays`,
:func:`ego_pose_road`, material ids ``MAT_*``.

All geometry lives in a *road frame*: x along the road (the ego drives towards +x), y to the left,
z up, ground at z = 0. ``World.T_world_road`` places the road frame in the dataset's global frame,
so written poses are general rigid transforms, not a special axis-aligned case.

Shapes are analytic so that depth truth is exact: the ground plane (bounded by a radius), axis-
aligned boxes (road-side kerbs and sidewalks, buildings, vehicle parts, injected trailers and
billboards), vertical cylinders (poles, trunks) and axis-aligned ellipsoids (tree crowns). A box,
cylinder or ellipsoid may move with a constant velocity and exist only inside a time window
(driving vehicles; injected objects). :func:`cast_rays` intersects every ray of a sensor with every
primitive at once: a bounding-sphere broad phase written as one matrix product gives candidate
(ray, primitive) pairs, and the exact tests run vectorised over all pairs; no per-ray loops.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Primitives",
    "Hits",
    "World",
    "build_world",
    "cast_rays",
    "add_primitive",
    "remove_object",
    "ego_pose_road",
    "MATERIAL_NAMES",
]

# Material ids (index into MATERIAL_NAMES). 0 = sky / no hit.
MAT_SKY, MAT_ROAD, MAT_OFFROAD, MAT_SIDEWALK, MAT_KERB, MAT_FACADE, MAT_VEHICLE = 0, 1, 2, 3, 4, 5, 6
MAT_GLASS, MAT_TYRE, MAT_POLE, MAT_TRUNK, MAT_FOLIAGE, MAT_TRAILER, MAT_BILLBOARD = 7, 8, 9, 10, 11, 12, 13
MAT_EGO = 14  # the ego vehicle's own body (labelgen.synthetic.egobody); never in the world's primitives
MATERIAL_NAMES = (
    "sky",
    "road",
    "offroad",
    "sidewalk",
    "kerb",
    "facade",
    "vehicle",
    "glass",
    "tyre",
    "pole",
    "trunk",
    "foliage",
    "trailer",
    "billboard",
    "ego_body",
)

KIND_NONE, KIND_GROUND, KIND_BOX, KIND_CYL, KIND_ELL, KIND_QUAD = 0, 1, 2, 3, 4, 5

ROAD_HALF_WIDTH_M = 7.0  # four 3.5 m lanes
SIDEWALK_OUTER_M = 10.0
GROUND_RADIUS_M = 250.0  # ground beyond this distance from the ray origin counts as sky (horizon)
_EPS_T = 1e-6


@dataclass
class Primitives:
    """Analytic shapes of one world, as parallel arrays (road frame, metres, seconds).

    Boxes: ``box_min``/``box_max`` (B, 3). Cylinders (vertical): ``cyl`` (C, 5) = cx, cy, radius,
    z0, z1. Ellipsoids: ``ell`` (E, 6) = cx, cy, cz, rx, ry, rz. Quads (vertical two-sided
    rectangles at any yaw): ``quad`` (Q, 6) = cx, cy, cz, yaw of the horizontal edge, half width,
    half height. Every primitive index p (boxes first, then cylinders, ellipsoids, quads) has a material, an
    object id (several primitives form one object, e.g. a vehicle), an RGB base colour, a
    velocity (3,) and an existence window ``[t0, t1]`` in seconds since the scene start.
    """

    box_min: np.ndarray
    box_max: np.ndarray
    cyl: np.ndarray
    ell: np.ndarray
    quad: np.ndarray
    material: np.ndarray
    object_id: np.ndarray
    colour: np.ndarray
    velocity: np.ndarray
    window: np.ndarray

    @property
    def n_box(self) -> int:
        return len(self.box_min)

    @property
    def n_cyl(self) -> int:
        return len(self.cyl)

    @property
    def n_ell(self) -> int:
        return len(self.ell)

    @property
    def count(self) -> int:
        return len(self.material)


class _Builder:
    """Collects primitives; ``finish`` orders them boxes, cylinders, ellipsoids."""

    def __init__(self) -> None:
        self.items: list[tuple[int, np.ndarray, int, int, tuple, tuple, tuple]] = []
        self.next_object = 1

    def new_object(self) -> int:
        self.next_object += 1
        return self.next_object - 1

    def add(
        self, kind: int, params, material: int, obj: int, colour, velocity=(0.0, 0.0, 0.0), window=(-np.inf, np.inf)
    ) -> None:
        self.items.append(
            (kind, np.asarray(params, dtype=np.float64), material, obj, tuple(colour), tuple(velocity), tuple(window))
        )

    def box(self, lo, hi, material, obj, colour, **kw) -> None:
        self.add(KIND_BOX, np.concatenate([lo, hi]), material, obj, colour, **kw)

    def finish(self) -> Primitives:
        order = sorted(range(len(self.items)), key=lambda i: (self.items[i][0], i))
        items = [self.items[i] for i in order]
        boxes = [it[1] for it in items if it[0] == KIND_BOX]
        cyls = [it[1] for it in items if it[0] == KIND_CYL]
        ells = [it[1] for it in items if it[0] == KIND_ELL]
        quads = [it[1] for it in items if it[0] == KIND_QUAD]
        b = np.array(boxes).reshape(-1, 6)
        return Primitives(
            box_min=b[:, :3].copy(),
            box_max=b[:, 3:].copy(),
            cyl=np.array(cyls).reshape(-1, 5),
            ell=np.array(ells).reshape(-1, 6),
            quad=np.array(quads).reshape(-1, 6),
            material=np.array([it[2] for it in items], dtype=np.int16),
            object_id=np.array([it[3] for it in items], dtype=np.int32),
            colour=np.array([it[4] for it in items], dtype=np.float64).reshape(-1, 3),
            velocity=np.array([it[5] for it in items], dtype=np.float64).reshape(-1, 3),
            window=np.array([it[6] for it in items], dtype=np.float64).reshape(-1, 2),
        )


@dataclass
class World:
    """One procedural scene: primitives, ego motion and lighting.

    The ego (rear-axle origin on the ground, as in nuScenes) drives along the road at
    ``speed_mps`` with a gentle lateral sway; :func:`ego_pose_road` gives its exact pose.
    """

    prims: Primitives
    T_world_road: np.ndarray
    speed_mps: float
    lane_y_m: float
    sway_amp_m: float
    sway_period_s: float
    sun_dir: np.ndarray
    seed: int
    builder: _Builder | None = field(default=None, repr=False)  # kept so injections can add primitives


def ego_pose_road(world: World, t_s: float) -> np.ndarray:
    """``T_road_ego`` at ``t_s`` seconds after the scene start (planar: yaw only, z = 0)."""
    w = 2.0 * np.pi / world.sway_period_s
    x = world.speed_mps * t_s
    y = world.lane_y_m + world.sway_amp_m * np.sin(w * t_s)
    dy = world.sway_amp_m * w * np.cos(w * t_s)
    yaw = np.arctan2(dy, world.speed_mps)
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [x, y, 0.0]
    return T


def _vehicle(bld: _Builder, rng: np.random.Generator, x: float, y: float, heading: float, velocity, kind: str) -> None:
    """A vehicle as boxes (body, cabin or cargo box, four wheels), aligned with the road."""
    obj = bld.new_object()
    colour = rng.uniform(0.15, 0.85, 3) if rng.random() < 0.7 else np.full(3, rng.uniform(0.2, 0.8))
    if kind == "van":
        length, width, body_top, cab_top = rng.uniform(5.0, 6.0), 2.0, 2.3, 2.3
    else:
        length, width, body_top, cab_top = rng.uniform(4.0, 4.8), rng.uniform(1.7, 1.9), 1.0, 1.5
    hx, hy = length / 2, width / 2
    bld.box([x - hx, y - hy, 0.3], [x + hx, y + hy, body_top], MAT_VEHICLE, obj, colour, velocity=velocity)
    if kind != "van":
        # Cabin set back from the bonnet (the "front" is +x for heading +1).
        c0 = x - heading * 0.1 * length
        bld.box(
            [c0 - 0.27 * length, y - hy + 0.1, body_top],
            [c0 + 0.27 * length, y + hy - 0.1, cab_top],
            MAT_GLASS,
            obj,
            colour,
            velocity=velocity,
        )
    else:
        wx = x + heading * (hx - 0.5)
        bld.box(
            [wx - 0.45, y - hy + 0.05, 1.2], [wx + 0.45, y + hy - 0.05, 2.0], MAT_GLASS, obj, colour, velocity=velocity
        )
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx = x + sx * (hx - 0.8)
            cy = y + sy * (hy - 0.1)
            bld.box(
                [cx - 0.32, cy - 0.13, 0.0],
                [cx + 0.32, cy + 0.13, 0.64],
                MAT_TYRE,
                obj,
                (0.08, 0.08, 0.08),
                velocity=velocity,
            )


def build_world(seed: int, duration_s: float) -> World:
    """A random street for ``seed`` covering an ego drive of ``duration_s`` seconds."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5CE7E]))
    speed = float(rng.uniform(5.0, 10.0))
    travel = speed * duration_s
    x_lo, x_hi = -90.0, travel + 110.0
    bld = _Builder()

    # Sidewalks (top at 15 cm) with a granite kerb strip; one object each.
    for side in (-1, 1):
        y_in, y_out = side * ROAD_HALF_WIDTH_M, side * SIDEWALK_OUTER_M
        obj = bld.new_object()
        bld.box([x_lo, min(y_in, y_out), 0.0], [x_hi, max(y_in, y_out), 0.15], MAT_SIDEWALK, obj, (0.62, 0.61, 0.58))
        y_k = side * (ROAD_HALF_WIDTH_M + 0.25)
        bld.box([x_lo, min(y_in, y_k), 0.0], [x_hi, max(y_in, y_k), 0.17], MAT_KERB, obj, (0.72, 0.72, 0.70))

    # Buildings: a row of boxes with gaps on both sides.
    for side in (-1, 1):
        x = x_lo + rng.uniform(0, 8)
        while x < x_hi:
            width = rng.uniform(8.0, 26.0)
            setback = rng.uniform(11.0, 15.0)
            depth = rng.uniform(10.0, 20.0)
            height = rng.uniform(6.0, 26.0)
            y0, y1 = side * setback, side * (setback + depth)
            colour = rng.uniform(0.35, 0.8, 3) * np.array([1.0, 0.95, 0.85])
            bld.box([x, min(y0, y1), 0.0], [x + width, max(y0, y1), height], MAT_FACADE, bld.new_object(), colour)
            x += width + (rng.uniform(0.0, 7.0) if rng.random() < 0.6 else 0.0)

    # Parked vehicles along the left kerb.
    x = x_lo + rng.uniform(0, 10)
    while x < x_hi:
        if rng.random() < 0.55:
            _vehicle(bld, rng, x, 5.7, 1.0, (0.0, 0.0, 0.0), "van" if rng.random() < 0.2 else "car")
        x += rng.uniform(7.0, 16.0)

    # Driving vehicles move with the ego: ahead of and behind it in its lane at its nominal speed,
    # and a platoon in the outer lane at a slightly different speed. Traffic moving fast relative
    # to the ego (oncoming cars) is left out on purpose: cameras fire up to 43 ms before the LiDAR
    # sweep time, so such objects would disagree between LiDAR and image by up to a metre and
    # clean images would fail the filters for reasons that are not labelled failure patterns.
    lead = rng.uniform(14.0, 30.0)
    _vehicle(bld, rng, lead, -1.75, 1.0, (speed, 0.0, 0.0), "car")
    if rng.random() < 0.6:
        _vehicle(bld, rng, -rng.uniform(12.0, 25.0), -1.75, 1.0, (speed, 0.0, 0.0), "car")
    platoon_v = speed + rng.uniform(-0.5, 0.5)
    x = -rng.uniform(30.0, 50.0)
    while x < 80.0:
        _vehicle(bld, rng, x, -5.25, 1.0, (platoon_v, 0.0, 0.0), "van" if rng.random() < 0.25 else "car")
        x += rng.uniform(25.0, 50.0)

    # Poles with a lamp arm, and trees, on both sidewalks.
    for side in (-1, 1):
        x = x_lo + rng.uniform(0, 20)
        while x < x_hi:
            obj = bld.new_object()
            h = rng.uniform(6.0, 8.0)
            yp = side * 7.7
            bld.add(KIND_CYL, [x, yp, 0.12, 0.0, h], MAT_POLE, obj, (0.55, 0.56, 0.58))
            arm_end = yp - side * 1.6
            bld.box(
                [x - 0.08, min(yp, arm_end), h - 0.15],
                [x + 0.08, max(yp, arm_end), h],
                MAT_POLE,
                obj,
                (0.55, 0.56, 0.58),
            )
            x += rng.uniform(20.0, 32.0)
        x = x_lo + rng.uniform(5, 20)
        while x < x_hi:
            obj = bld.new_object()
            yt = side * 9.0
            trunk_h = rng.uniform(2.0, 3.0)
            r = rng.uniform(1.5, 2.4)
            bld.add(
                KIND_CYL, [x, yt, rng.uniform(0.15, 0.25), 0.0, trunk_h + 0.5 * r], MAT_TRUNK, obj, (0.36, 0.26, 0.17)
            )
            bld.add(
                KIND_ELL,
                [x, yt, trunk_h + r * 0.9, r, r, r * rng.uniform(1.0, 1.3)],
                MAT_FOLIAGE,
                obj,
                rng.uniform([0.15, 0.32, 0.1], [0.3, 0.5, 0.2]),
            )
            x += rng.uniform(14.0, 30.0)

    theta = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(theta), np.sin(theta)
    T_world_road = np.eye(4)
    T_world_road[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T_world_road[:2, 3] = rng.uniform(300.0, 2000.0, 2)
    sun_el, sun_az = np.radians(rng.uniform(30, 60)), rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(sun_el) * np.cos(sun_az), np.cos(sun_el) * np.sin(sun_az), np.sin(sun_el)])
    world = World(
        prims=bld.finish(),
        T_world_road=T_world_road,
        speed_mps=speed,
        lane_y_m=-1.75,
        sway_amp_m=float(rng.uniform(0.15, 0.4)),
        sway_period_s=float(rng.uniform(6.0, 12.0)),
        sun_dir=sun,
        seed=seed,
        builder=bld,
    )
    return world


def add_primitive(world: World, kind: int, params, material: int, colour, window=(-np.inf, np.inf)) -> int:
    """Add one static primitive (used by failure injection) and rebuild the arrays; returns its object id."""
    bld = world.builder
    if bld is None:
        raise ValueError("world has no builder; build it with build_world()")
    obj = bld.new_object()
    bld.add(kind, params, material, obj, colour, window=window)
    world.prims = bld.finish()
    return obj


def remove_object(world: World, obj: int) -> None:
    """Remove every primitive of object ``obj`` (an injected object that failed its placement check)
    and rebuild the arrays. Other object ids are unchanged."""
    bld = world.builder
    if bld is None:
        raise ValueError("world has no builder; build it with build_world()")
    bld.items = [it for it in bld.items if it[3] != obj]
    world.prims = bld.finish()


@dataclass
class Hits:
    """Nearest hit per ray: parameter ``t`` (inf = none; for rays with unit camera-z this is the
    z-depth, for unit rays the range), primitive index ``prim`` (-1 = ground or none), ``kind``,
    ``material``, ``object_id`` (0 = ground/none), hit ``point`` and unit ``normal`` (road frame), and
    ``local`` = the hit point in the object's own frame at t = 0 (for textures of moving objects)."""

    t: np.ndarray
    prim: np.ndarray
    kind: np.ndarray
    material: np.ndarray
    object_id: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    local: np.ndarray


def _box_pairs(o, d, lo, hi):
    """Slab test for pairs: the entry parameter (inf = miss). Per-axis loops avoid slow axis=1
    reductions over length-3 rows."""
    t_near = np.full(len(d), -np.inf)
    t_far = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / d[:, k]
            t1 = (lo[:, k] - o[:, k] if o.ndim == 2 else lo[:, k] - o[k]) * inv
            t2 = (hi[:, k] - o[:, k] if o.ndim == 2 else hi[:, k] - o[k]) * inv
            # fmin/fmax ignore the NaN of 0 * inf (a ray exactly on a slab plane): unconstrained.
            t_near = np.fmax(t_near, np.fmin(t1, t2))
            t_far = np.fmin(t_far, np.fmax(t1, t2))
    ok = (t_near <= t_far) & (t_near > _EPS_T)
    return np.where(ok, t_near, np.inf)


def _cyl_pairs(o, d, cyl):
    """Vertical finite cylinder (side and top cap) for pairs; returns the entry parameter."""
    ox, oy = o[:, 0] - cyl[:, 0], o[:, 1] - cyl[:, 1]
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = ox * d[:, 0] + oy * d[:, 1]
    c = ox * ox + oy * oy - cyl[:, 2] ** 2
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
    z = o[:, 2] + t_side * d[:, 2]
    side_ok = (disc >= 0) & (a > 0) & (t_side > _EPS_T) & (z >= cyl[:, 3]) & (z <= cyl[:, 4])
    t = np.where(side_ok, t_side, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_cap = (cyl[:, 4] - o[:, 2]) / d[:, 2]
        px, py = ox + t_cap * d[:, 0], oy + t_cap * d[:, 1]
    cap_ok = (d[:, 2] < 0) & (t_cap > _EPS_T) & (px * px + py * py <= cyl[:, 2] ** 2)
    return np.where(cap_ok & (t_cap < t), t_cap, t)


def _ell_pairs(o, d, ell):
    """Axis-aligned ellipsoid for pairs (scaled to a unit sphere); returns the entry parameter."""
    r = ell[:, 3:6]
    oc = (o - ell[:, :3]) / r
    dd = d / r
    a = np.einsum("ij,ij->i", dd, dd)
    b = np.einsum("ij,ij->i", oc, dd)
    c = np.einsum("ij,ij->i", oc, oc) - 1.0
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > _EPS_T), t, np.inf)


def _quad_pairs(o, d, quad):
    """Vertical two-sided rectangle for pairs; returns the hit parameter."""
    ux, uy = np.cos(quad[:, 3]), np.sin(quad[:, 3])
    nx, ny = -uy, ux
    ocx, ocy, ocz = quad[:, 0] - o[:, 0], quad[:, 1] - o[:, 1], quad[:, 2] - o[:, 2]
    dn = d[:, 0] * nx + d[:, 1] * ny
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ocx * nx + ocy * ny) / dn
    a = (t * d[:, 0] - ocx) * ux + (t * d[:, 1] - ocy) * uy
    b = t * d[:, 2] - ocz
    ok = (dn != 0) & (t > _EPS_T) & (np.abs(a) <= quad[:, 4]) & (np.abs(b) <= quad[:, 5])
    return np.where(ok, t, np.inf)


def _bounding_spheres(prims: Primitives, time_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres (P, 3) and radii (P,) at ``time_s``; ``active`` (P,) from the existence windows."""
    centres = (
        np.concatenate(
            [
                (prims.box_min + prims.box_max) / 2,
                np.column_stack([prims.cyl[:, 0], prims.cyl[:, 1], (prims.cyl[:, 3] + prims.cyl[:, 4]) / 2]),
                prims.ell[:, :3],
                prims.quad[:, :3],
            ]
        )
        + prims.velocity * time_s
    )
    radii = (
        np.concatenate(
            [
                np.linalg.norm(prims.box_max - prims.box_min, axis=1) / 2,
                np.hypot(prims.cyl[:, 2], (prims.cyl[:, 4] - prims.cyl[:, 3]) / 2),
                prims.ell[:, 3:6].max(axis=1),
                np.hypot(prims.quad[:, 4], prims.quad[:, 5]),
            ]
        )
        * (1 + 1e-9)
        + 1e-9
    )
    active = (prims.window[:, 0] <= time_s) & (time_s <= prims.window[:, 1])
    return centres, radii, active


def _tiles(n: int, grid: tuple[int, int] | None, tile: int) -> list[np.ndarray]:
    """Ray index groups: square blocks of an image-like (rows, cols) ray grid, else runs of rays."""
    if grid is None:
        return [np.arange(s, min(n, s + tile * tile)) for s in range(0, n, tile * tile)]
    rows, cols = grid
    idx = np.arange(rows * cols).reshape(rows, cols)
    return [idx[r : r + tile, c : c + tile].ravel() for r in range(0, rows, tile) for c in range(0, cols, tile)]


def cast_rays(
    world: World,
    origin: np.ndarray,
    dirs: np.ndarray,
    time_s: float,
    max_t: float = np.inf,
    grid: tuple[int, int] | None = None,
    tile: int = 32,
) -> Hits:
    """Nearest surface along every ray ``origin + t * dirs`` (road frame) at scene time ``time_s``.

    ``dirs`` (N, 3) need not be unit: ``t`` is in units of ``|dirs|`` (unit camera-z rays give
    z-depth directly). Hits with ``t > max_t`` count as misses. Moving primitives are placed at
    ``time_s``; primitives outside their existence window are skipped. ``grid`` = (rows, cols) when
    the rays form an image-like grid (row-major): neighbouring rays are then tested as tiles.

    Broad phase, per tile of rays: the cone around the tile's rays is tested against every
    primitive's bounding sphere, then each ray against the surviving spheres; the exact tests run
    vectorised over the remaining (ray, primitive) pairs. The result does not depend on the tiling.
    """
    prims = world.prims
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    n = len(d)
    centres, radii, active = _bounding_spheres(prims, time_s)
    act_idx = np.nonzero(active)[0]
    oc_all = centres[act_idx] - o
    dist_all = np.linalg.norm(oc_all, axis=1)
    r_all = radii[act_idx]
    if np.isfinite(max_t):
        # Spheres entirely beyond the range limit cannot give a hit (max_t is in units of |d|).
        keep = dist_all - r_all <= max_t * float(np.sqrt(np.max(np.einsum("ij,ij->i", d, d))))
        act_idx, oc_all, dist_all, r_all = act_idx[keep], oc_all[keep], dist_all[keep], r_all[keep]
    # Half-angle subtended by each sphere (pi when the origin is inside it).
    inside = dist_all <= r_all
    half = np.where(inside, np.pi, np.arcsin(np.clip(r_all / np.maximum(dist_all, 1e-12), 0.0, 1.0)))
    dir_all = oc_all / np.maximum(dist_all, 1e-12)[:, None]
    occ_all = dist_all**2 - r_all**2
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    dd = np.einsum("ij,ij->i", d, d)
    best_t = np.full(n, np.inf)
    best_p = np.full(n, -1, dtype=np.int64)
    shift = prims.velocity * time_s
    for idx in _tiles(n, grid, tile):
        axis = unit[idx].sum(axis=0)
        axis /= np.linalg.norm(axis)
        cone = np.arccos(np.clip(np.min(unit[idx] @ axis), -1.0, 1.0))
        ang = np.arccos(np.clip(dir_all @ axis, -1.0, 1.0))
        sel = np.nonzero(ang <= cone + half + 1e-9)[0]
        if len(sel) == 0:
            continue
        b = d[idx] @ oc_all[sel].T  # (n_tile, P_tile)
        occ = occ_all[sel]
        cand = (b * b - dd[idx, None] * occ[None, :] >= 0) & ((b > 0) | (occ[None, :] < 0))
        ray_i, pj = np.nonzero(cand)
        if len(ray_i) == 0:
            continue
        p = act_idx[sel[pj]]
        ray = idx[ray_i]
        t = np.full(len(p), np.inf)
        is_box = p < prims.n_box
        is_cyl = (p >= prims.n_box) & (p < prims.n_box + prims.n_cyl)
        n_bce = prims.n_box + prims.n_cyl + prims.n_ell
        is_ell = (p >= prims.n_box + prims.n_cyl) & (p < n_bce)
        is_quad = p >= n_bce
        if is_quad.any():
            pq = p[is_quad]
            oo = np.broadcast_to(o, (len(pq), 3)) - shift[pq]
            t[is_quad] = _quad_pairs(oo, d[ray[is_quad]], prims.quad[pq - n_bce])
        if is_box.any():
            pb = p[is_box]
            # Move the ray origin instead of the (moving) box.
            t[is_box] = _box_pairs(o - shift[pb], d[ray[is_box]], prims.box_min[pb], prims.box_max[pb])
        if is_cyl.any():
            pc = p[is_cyl]
            t[is_cyl] = _cyl_pairs(o - shift[pc], d[ray[is_cyl]], prims.cyl[pc - prims.n_box])
        if is_ell.any():
            pe = p[is_ell]
            t[is_ell] = _ell_pairs(o - shift[pe], d[ray[is_ell]], prims.ell[pe - prims.n_box - prims.n_cyl])
        hit = np.isfinite(t)
        ray, p, t = ray[hit], p[hit], t[hit]
        np.minimum.at(best_t, ray, t)
        win = t == best_t[ray]
        best_p[ray[win]] = p[win]

    # Ground plane z = 0, bounded at GROUND_RADIUS_M of horizontal distance (the horizon).
    with np.errstate(divide="ignore", invalid="ignore"):
        t_g = -o[2] / d[:, 2]
        g_dist = np.hypot(t_g * d[:, 0], t_g * d[:, 1])
    g_ok = (d[:, 2] < 0) & (t_g > _EPS_T) & (g_dist < GROUND_RADIUS_M) & (t_g < best_t)
    best_t = np.where(g_ok, t_g, best_t)
    best_p = np.where(g_ok, -1, best_p)
    kind = np.where(g_ok, KIND_GROUND, KIND_NONE).astype(np.int8)
    too_far = best_t > max_t
    best_t[too_far] = np.inf
    best_p[too_far] = -1
    kind[too_far] = KIND_NONE
    hit_obj = best_p >= 0
    ph = best_p[hit_obj]
    kind[hit_obj] = np.select(
        [ph < prims.n_box, ph < prims.n_box + prims.n_cyl, ph < prims.n_box + prims.n_cyl + prims.n_ell],
        [KIND_BOX, KIND_CYL, KIND_ELL],
        KIND_QUAD,
    )
    return _finish_hits(world, o, d, best_t, best_p, kind, time_s)


def _finish_hits(world: World, o, d, t, p, kind, time_s) -> Hits:
    """Points, normals, materials and object-local coordinates of the winning hits."""
    prims = world.prims
    n = len(t)
    point = np.zeros((n, 3))
    normal = np.zeros((n, 3))
    local = np.zeros((n, 3))
    material = np.zeros(n, dtype=np.int16)
    object_id = np.zeros(n, dtype=np.int32)
    hit = np.isfinite(t)
    point[hit] = o + t[hit, None] * d[hit]

    g = kind == KIND_GROUND
    normal[g] = (0.0, 0.0, 1.0)
    local[g] = point[g]
    ay = np.abs(point[g, 1])
    material[g] = np.where(ay < ROAD_HALF_WIDTH_M, MAT_ROAD, np.where(ay < SIDEWALK_OUTER_M, MAT_SIDEWALK, MAT_OFFROAD))

    obj = p >= 0
    pi = p[obj]
    material[obj] = prims.material[pi]
    object_id[obj] = prims.object_id[pi]
    loc = point[obj] - prims.velocity[pi] * time_s
    local[obj] = loc
    nrm = np.zeros((len(pi), 3))
    kb = kind[obj] == KIND_BOX
    if kb.any():
        pb = pi[kb]
        c = (prims.box_min[pb] + prims.box_max[pb]) / 2
        h = (prims.box_max[pb] - prims.box_min[pb]) / 2
        q = (loc[kb] - c) / h  # the entry face is where |q| = 1
        ax = np.argmax(np.abs(q), axis=1)
        nb = np.zeros((len(pb), 3))
        nb[np.arange(len(pb)), ax] = np.sign(q[np.arange(len(pb)), ax])
        nrm[kb] = nb
    kc = kind[obj] == KIND_CYL
    if kc.any():
        cy = prims.cyl[pi[kc] - prims.n_box]
        rel = loc[kc, :2] - cy[:, :2]
        top = np.abs(loc[kc, 2] - cy[:, 4]) < 1e-6
        nc = np.column_stack([rel / cy[:, 2:3], np.zeros(len(cy))])
        nc[top] = (0.0, 0.0, 1.0)
        nrm[kc] = nc
    ke = kind[obj] == KIND_ELL
    if ke.any():
        el = prims.ell[pi[ke] - prims.n_box - prims.n_cyl]
        nrm[ke] = (loc[ke] - el[:, :3]) / el[:, 3:6] ** 2
    kq = kind[obj] == KIND_QUAD
    if kq.any():
        q = prims.quad[pi[kq] - prims.n_box - prims.n_cyl - prims.n_ell]
        ux, uy = np.cos(q[:, 3]), np.sin(q[:, 3])
        nq = np.column_stack([-uy, ux, np.zeros(len(q))])
        # Two-sided: the normal faces the incoming ray.
        flip = np.einsum("ij,ij->i", nq, d[obj][kq]) > 0
        nq[flip] *= -1
        nrm[kq] = nq
        # Texture coordinates (a, a, z): along the quad whichever horizontal axis is picked.
        a = (loc[kq, 0] - q[:, 0]) * ux + (loc[kq, 1] - q[:, 1]) * uy
        lq = np.column_stack([a, a, loc[kq, 2]])
        loc_all = local[obj]
        loc_all[kq] = lq
        local[obj] = loc_all
    norms = np.linalg.norm(nrm, axis=1, keepdims=True)
    normal[obj] = nrm / np.where(norms > 0, norms, 1.0)
    return Hits(t=t, prim=p, kind=kind, material=material, object_id=object_id, point=point, normal=normal, local=local)
