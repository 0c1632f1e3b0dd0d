"""Camera rendering of a synthetic world: exact z-depth, shaded and procedurally textured RGB.

Public: :func:`render_camera`, :func:`value_noise`, :func:`shade`, :func:`encode_jpeg`,
:class:`CameraRender`.

Rays go through pixel centres (:func:`labelgen.geometry.pixel_rays`, camera-z = 1), so the ray
parameter of the nearest hit *is* the camera z-depth of that pixel, exactly the quantity labelgen
projects LiDAR to. Textures are functions of the hit point in the object's own frame (asphalt
grain and lane markings, sidewalk tiles, facade windows, bark, leaves, posters), so images carry
real, depth-consistent texture: the filters' sharpness (variance of the Laplacian) and exposure
(clipped pixels) behave as on camera images.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from labelgen.geometry import pixel_rays
from labelgen.synthetic import scene as sc
from labelgen.synthetic.egobody import EGO_OBJECT_ID, EgoBody, cast_body
from labelgen.synthetic.rig import CameraSpec

__all__ = ["CameraRender", "render_camera", "value_noise", "shade", "encode_jpeg"]


@dataclass
class CameraRender:
    """``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 z-depth (0 = sky), ``object_id`` (H, W)
    int32 (0 = ground or sky) and ``material`` (H, W) int16 of one camera image."""

    rgb: np.ndarray
    depth: np.ndarray
    object_id: np.ndarray
    material: np.ndarray


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Uniform [0, 1) per integer lattice point (a 64-bit integer mix, wraps by design)."""
    h = (ix.astype(np.int64).view(np.uint64) * np.uint64(0x9E3779B185EBCA87)) ^ (
        iy.astype(np.int64).view(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
    )
    h ^= np.uint64((seed * 0x165667B19E3779F9) & 0xFFFFFFFFFFFFFFFF)
    h ^= h >> np.uint64(29)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(32)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def value_noise(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """Smooth 2-D value noise in [0, 1] at lattice spacing 1 (bilinear with smoothstep weights)."""
    fa, fb = np.floor(a), np.floor(b)
    ia, ib = fa.astype(np.int64), fb.astype(np.int64)
    u, v = a - fa, b - fb
    u = u * u * (3 - 2 * u)
    v = v * v * (3 - 2 * v)
    n00, n10 = _hash(ia, ib, seed), _hash(ia + 1, ib, seed)
    n01, n11 = _hash(ia, ib + 1, seed), _hash(ia + 1, ib + 1, seed)
    return (n00 * (1 - u) + n10 * u) * (1 - v) + (n01 * (1 - u) + n11 * u) * v


def _fbm(a, b, seed, octaves=3):
    total, amp, norm = 0.0, 1.0, 0.0
    for k in range(octaves):
        total = total + amp * value_noise(a * (2**k), b * (2**k), seed + 17 * k)
        norm += amp
        amp *= 0.5
    return total / norm


def _face_coords(local: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2-D texture coordinates on a face: (horizontal along the face, height) or (x, y) on tops."""
    horiz = np.where(np.abs(normal[:, 0]) > np.abs(normal[:, 1]), local[:, 1], local[:, 0])
    top = np.abs(normal[:, 2]) > 0.5
    return np.where(top, local[:, 0], horiz), np.where(top, local[:, 1], local[:, 2])


def _albedo(h: sc.Hits, prims: sc.Primitives, seed: int, ego_colour=None) -> np.ndarray:
    """Base colour (N, 3) in [0, 1] of every hit from its material and texture coordinates
    (``ego_colour``: the paint of the ego body, :data:`~labelgen.synthetic.scene.MAT_EGO` hits)."""
    n = len(h.t)
    col = np.zeros((n, 3))
    m, p, loc = h.material, h.prim, h.local
    base = prims.colour[np.maximum(p, 0)] if prims.count else np.zeros((n, 3))
    base = np.where((p >= 0)[:, None], base, 0.0)

    def sel(mat):
        return np.nonzero(m == mat)[0]

    i = sel(sc.MAT_ROAD)
    if len(i):
        x, y = loc[i, 0], loc[i, 1]
        grain = (
            0.30 + 0.10 * (_fbm(x * 0.5, y * 0.5, seed + 1) - 0.5) + 0.12 * (value_noise(x * 9, y * 9, seed + 2) - 0.5)
        )
        c = np.repeat(grain[:, None], 3, axis=1) * np.array([0.97, 1.0, 1.04])
        ay = np.abs(y)
        dash = (np.mod(x, 9.0) < 3.0) & (np.abs(ay - 3.5) < 0.075)
        edge = np.abs(ay - 6.75) < 0.08
        centre = np.abs(ay - 0.12) < 0.06
        white = dash | edge
        c[white] = 0.82 + 0.05 * (value_noise(x[white] * 4, y[white] * 4, seed + 3)[:, None] - 0.5)
        c[centre] = np.array([0.85, 0.70, 0.18])
        col[i] = c
    i = sel(sc.MAT_OFFROAD)
    if len(i):
        x, y = loc[i, 0], loc[i, 1]
        t = _fbm(x * 0.3, y * 0.3, seed + 4)
        col[i] = np.array([0.30, 0.38, 0.16]) * (0.7 + 0.6 * t)[:, None] + 0.1 * (
            value_noise(x * 6, y * 6, seed + 5)[:, None] - 0.5
        )
    for mat in (sc.MAT_SIDEWALK, sc.MAT_KERB):
        i = sel(mat)
        if len(i):
            a, b = _face_coords(loc[i], h.normal[i])
            c = np.where((p[i] >= 0)[:, None], base[i], np.array([0.62, 0.61, 0.58]))
            joint = (
                (np.mod(a, 1.0) < 0.03) | (np.mod(b, 1.0) < 0.03) if mat == sc.MAT_SIDEWALK else np.zeros(len(i), bool)
            )
            c = c * (0.85 + 0.3 * value_noise(a * 5, b * 5, seed + 6))[:, None]
            c[joint] *= 0.6
            col[i] = c
    i = sel(sc.MAT_FACADE)
    if len(i):
        a, b = _face_coords(loc[i], h.normal[i])
        top = np.abs(h.normal[i, 2]) > 0.5
        wall = base[i] * (0.85 + 0.3 * _fbm(a * 1.5, b * 1.5, seed + 7))[:, None]
        # Windows: 2.6 m wide cells per 3.2 m floor, from the second metre up.
        ca, cb = np.mod(a, 2.6), np.mod(b, 3.2)
        win = (ca > 0.6) & (ca < 2.0) & (cb > 1.0) & (cb < 2.6) & (b > 1.0)
        shade_win = 0.10 + 0.25 * _hash(np.floor(a / 2.6), np.floor(b / 3.2), seed + 8)
        glass = np.stack([shade_win * 0.8, shade_win * 0.9, shade_win * 1.2], axis=1)
        c = np.where(win[:, None], glass, wall)
        c[top] = 0.3 + 0.1 * value_noise(a[top] * 2, b[top] * 2, seed + 9)[:, None]
        col[i] = c
    i = sel(sc.MAT_VEHICLE)
    if len(i):
        a, b = _face_coords(loc[i], h.normal[i])
        col[i] = base[i] * (0.92 + 0.16 * value_noise(a * 3, b * 3, seed + 10))[:, None]
        stripe = np.abs(b - 0.75) < 0.03  # a trim line gives the body an edge to see
        col[i[stripe]] *= 0.5
    i = sel(sc.MAT_GLASS)
    if len(i):
        a, b = _face_coords(loc[i], h.normal[i])
        col[i] = np.array([0.12, 0.14, 0.18]) + 0.1 * value_noise(a * 2, b * 2, seed + 11)[:, None]
    i = sel(sc.MAT_TYRE)
    col[i] = 0.09
    i = sel(sc.MAT_POLE)
    if len(i):
        col[i] = base[i] * (0.9 + 0.2 * value_noise(loc[i, 2] * 3, loc[i, 0], seed + 12))[:, None]
    i = sel(sc.MAT_TRUNK)
    if len(i):
        ang = np.arctan2(h.normal[i, 1], h.normal[i, 0])
        col[i] = base[i] * (0.7 + 0.6 * value_noise(ang * 6, loc[i, 2] * 1.5, seed + 13))[:, None]
    i = sel(sc.MAT_FOLIAGE)
    if len(i):
        x, y, z = loc[i, 0], loc[i, 1], loc[i, 2]
        leaves = value_noise(x * 7 + z * 3, y * 7 - z * 3, seed + 14)
        col[i] = base[i] * (0.55 + 0.9 * leaves)[:, None]
    i = sel(sc.MAT_TRAILER)
    if len(i):
        # Failure pattern (a): a blank, nearly uniform trailer side (very low texture).
        a, b = _face_coords(loc[i], h.normal[i])
        col[i] = base[i] * (1.0 + 0.01 * (value_noise(a * 0.2, b * 0.2, seed + 15) - 0.5))[:, None]
    i = sel(sc.MAT_BILLBOARD)
    if len(i):
        # Failure pattern (c): a busy poster (sharp, well exposed) that a monocular model reads as 3-D.
        a, b = _face_coords(loc[i], h.normal[i])
        hue = _fbm(a * 0.35, b * 0.35, seed + 16)
        blocks = _hash(np.floor(a * 1.2), np.floor(b * 1.2), seed + 17)
        stripes = (np.mod(a * 3.0 + b * 1.5, 1.0) < 0.5).astype(np.float64)
        r = 0.25 + 0.55 * hue
        g = 0.2 + 0.6 * blocks
        bb = 0.25 + 0.45 * stripes * (1 - hue)
        # Fine print (12.5 cm cells): the image stays sharp even when the billboard is close.
        fine = 0.6 + 0.4 * (_hash(np.floor(a * 8.0), np.floor(b * 8.0), seed + 18) > 0.5)
        col[i] = np.stack([r, g, bb], axis=1) * fine[:, None]
    i = sel(sc.MAT_EGO)
    if len(i):
        # The ego body (labelgen.synthetic.egobody): paint with fine flakes, a static sky reflection
        # (brighter towards the lip), a dark rubber seal along the rim and a panel seam; all of it a
        # function of the ego-frame point, so it is the same in every frame.
        x, y = loc[i, 0], loc[i, 1]
        paint = np.asarray(ego_colour if ego_colour is not None else (0.6, 0.6, 0.6), dtype=np.float64)
        flakes = 0.94 + 0.12 * value_noise(x * 40.0, y * 40.0, seed + 19)
        c = paint[None, :] * flakes[:, None]
        c = c + 0.12 * np.clip(h.normal[i, 2], 0.0, 1.0)[:, None] * (0.5 + 0.5 * np.cos(3.0 * y))[:, None]
        rim = h.normal[i, 2] < 0.55  # the steep edge of the lip
        c[rim] = 0.07
        seam = np.abs(np.mod(y + 0.05, 0.45) - 0.225) < 0.008
        c[seam] *= 0.45
        col[i] = c
    return np.clip(col, 0.0, 1.0)


def sky_colour(dirs_unit: np.ndarray) -> np.ndarray:
    """Sky gradient from a pale horizon to a blue zenith (road-frame unit directions)."""
    up = np.clip(dirs_unit[:, 2], 0.0, 1.0)[:, None] ** 0.6
    horizon, zenith = np.array([0.84, 0.87, 0.90]), np.array([0.42, 0.58, 0.84])
    return horizon * (1 - up) + zenith * up


def shade(world: sc.World, hits: sc.Hits, dirs: np.ndarray, ego_colour=None) -> np.ndarray:
    """Linear RGB (N, 3) in [0, 1]: textured albedo x (ambient + Lambert sun), haze with distance;
    sky where there is no hit (``ego_colour``: the paint of ego-body hits)."""
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    out = sky_colour(unit)
    hit = np.isfinite(hits.t)
    if hit.any():
        alb = _albedo(hits, world.prims, world.seed, ego_colour)[hit]
        lam = np.clip(hits.normal[hit] @ world.sun_dir, 0.0, 1.0)
        # Faces turned away from the camera are lit by sky light only; a small specular term on
        # glass gives windows some life.
        light = 0.42 + 0.62 * lam
        rgb = alb * light[:, None]
        dist = hits.t[hit] * np.linalg.norm(dirs[hit], axis=1)
        haze = 1.0 - np.exp(-dist / 350.0)
        rgb = rgb * (1 - haze[:, None]) + np.array([0.84, 0.87, 0.90]) * haze[:, None]
        out[hit] = rgb
    return np.clip(out, 0.0, 1.0)


def render_camera(
    world: sc.World,
    cam: CameraSpec,
    T_road_cam: np.ndarray,
    time_s: float,
    noise_rng: np.random.Generator,
    ego_body: EgoBody | None = None,
) -> CameraRender:
    """Render one camera at scene time ``time_s`` with pose ``T_road_cam`` (4x4); ``ego_body``: the
    ego vehicle's body (:mod:`labelgen.synthetic.egobody`), drawn where the camera sees it (object id
    :data:`~labelgen.synthetic.egobody.EGO_OBJECT_ID`)."""
    rays_cam = pixel_rays(cam.K, cam.width, cam.height).reshape(-1, 3)
    dirs = rays_cam @ T_road_cam[:3, :3].T  # camera-z component stays 1 in the camera frame
    hits = sc.cast_rays(world, T_road_cam[:3, 3], dirs, time_s, grid=(cam.height, cam.width))
    if ego_body is not None:
        _add_body(hits, ego_body, cam, T_road_cam, dirs)
    rgb = shade(world, hits, dirs, None if ego_body is None else ego_body.colour)
    img = rgb * 255.0 + noise_rng.normal(0.0, 1.2, rgb.shape)
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3)
    depth = np.where(np.isfinite(hits.t), hits.t, 0.0).astype(np.float32).reshape(cam.height, cam.width)
    return CameraRender(
        rgb=img,
        depth=depth,
        object_id=hits.object_id.reshape(cam.height, cam.width),
        material=hits.material.reshape(cam.height, cam.width),
    )


def _add_body(hits: sc.Hits, body: EgoBody, cam: CameraSpec, T_road_cam: np.ndarray, dirs: np.ndarray) -> None:
    """Overwrite ``hits`` (in place) where the ego body is nearer than the world (it always is where
    it is seen): depth, material, object id, road-frame point and normal, ego-frame texture point."""
    bh = cast_body(body, cam.K, cam.T_ego_cam, cam.width, cam.height)
    t = bh.t.reshape(-1)
    on = np.flatnonzero(t < hits.t)
    if not len(on):
        return
    R_road_ego = T_road_cam[:3, :3] @ cam.T_ego_cam[:3, :3].T
    hits.t[on] = t[on]
    hits.prim[on] = -1
    hits.kind[on] = sc.KIND_ELL
    hits.material[on] = sc.MAT_EGO
    hits.object_id[on] = EGO_OBJECT_ID
    hits.point[on] = T_road_cam[:3, 3] + t[on, None] * dirs[on]
    hits.normal[on] = bh.normal.reshape(-1, 3)[on] @ R_road_ego.T
    hits.local[on] = bh.point.reshape(-1, 3)[on]


def encode_jpeg(rgb: np.ndarray, quality: int = 95) -> bytes:
    """JPEG bytes of an RGB uint8 image (libjpeg through OpenCV; deterministic)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG image")
    return buf.tobytes()
