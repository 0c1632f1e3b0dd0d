"""The ego vehicle's own body as its cameras see it: a static image region with true depth, no LiDAR.

Public: :data:`EGO_OBJECT_ID`, :class:`EgoBody`, :class:`BodyHits`, :func:`make_ego_body`,
:func:`cast_body`, :func:`body_mask`.

Real rigs see parts of their own vehicle: DDAD's cameras see the bonnet, the wings and the mirrors
at the image bottom. The LiDAR, mounted above, sees the ground behind that part of the body, so the
projected LiDAR paints ground depth onto the body and a dense label covers it. The synthetic world
reproduces this with a rear roof spoiler under ``CAM_BACK`` (a flat ellipsoid in the ego frame,
``EgoBody.ellipsoids``): it is rendered into that camera's images (with its true z-depth in the
truth maps) and is absent from every LiDAR sweep (a real sensor's self-returns are cut away by its
minimum range or its driver). The body moves with the cameras, so its image region is the same in
every frame of a scene: :func:`body_mask`, written by the generator as
``truth/egomask_<scene>_<camera>.png``.

Everything is in the ego frame (x forward, y left, z up, origin on the ground under the rear axle);
the body's surface texture is a function of the ego-frame hit point, so it is identical in every
frame. :func:`body_mask` needs only the body and a camera's ``K`` and ``T_ego_cam``, so a known
body model gives the mask of any camera (:mod:`labelgen.selfmask`'s ``geometry`` source).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labelgen.geometry import pixel_rays
from labelgen.synthetic import scene as sc

__all__ = ["EGO_OBJECT_ID", "EgoBody", "BodyHits", "make_ego_body", "cast_body", "body_mask"]

# Object id of body pixels in a render (primitives of the world have ids >= 1, ground/sky 0).
EGO_OBJECT_ID = -2
# Paint colours of the spoiler (linear RGB in [0, 1]): silver, graphite, dark blue, red, white.
_PAINTS = ((0.62, 0.63, 0.65), (0.2, 0.21, 0.23), (0.12, 0.17, 0.33), (0.55, 0.1, 0.09), (0.8, 0.8, 0.78))


@dataclass(frozen=True)
class EgoBody:
    """The ego body: ``ellipsoids`` (E, 6) = cx, cy, cz, rx, ry, rz in the ego frame (metres), and the
    paint ``colour`` (linear RGB in [0, 1])."""

    ellipsoids: np.ndarray
    colour: tuple[float, float, float]

    def to_json(self) -> dict:
        return {
            "frame": "ego (x forward, y left, z up, origin on the ground under the rear axle)",
            "ellipsoids": [[float(v) for v in e] for e in self.ellipsoids],
            "colour": [float(v) for v in self.colour],
        }

    @classmethod
    def from_json(cls, d: dict) -> EgoBody:
        return cls(np.asarray(d["ellipsoids"], dtype=np.float64).reshape(-1, 6), tuple(d["colour"]))


@dataclass
class BodyHits:
    """Nearest body hit per pixel of one camera: ``t`` (H, W) camera z-depth (inf = no body),
    ``point`` and ``normal`` (H, W, 3) in the ego frame."""

    t: np.ndarray
    point: np.ndarray
    normal: np.ndarray


def make_ego_body(cams, rng: np.random.Generator) -> EgoBody:
    """The spoiler under ``CAM_BACK`` of a rig (``cams``: :class:`~labelgen.synthetic.rig.CameraSpec`),
    placed from that camera's mounting: its top 12-14 cm below the lens, reaching 0.62-0.70 m behind
    it (about 12-16 % of the image, a curved band at the bottom). ``rng`` draws the size and paint."""
    back = next(c for c in cams if c.channel == "CAM_BACK")
    x, y, z = back.T_ego_cam[:3, 3]
    gap, reach, half_width, thick = rng.uniform(0.12, 0.14), rng.uniform(0.62, 0.7), rng.uniform(0.85, 0.95), 0.1
    ell = np.array([[x, y, z - gap - thick, reach, half_width, thick]])
    return EgoBody(ell, _PAINTS[int(rng.integers(len(_PAINTS)))])


def cast_body(body: EgoBody, K: np.ndarray, T_ego_cam: np.ndarray, width: int, height: int) -> BodyHits:
    """The body as seen by a camera (intrinsics ``K``, pose ``T_ego_cam``, pinhole) through its pixel
    centres; ``t`` is the camera z-depth (rays have unit camera z). The exact ray-ellipsoid test of the
    world's ray caster (:func:`labelgen.synthetic.scene.cast_rays`), run on every pixel at once."""
    rays = pixel_rays(np.asarray(K, np.float64), width, height).reshape(-1, 3)
    dirs = rays @ np.asarray(T_ego_cam)[:3, :3].T
    origin = np.asarray(T_ego_cam)[:3, 3]
    n = len(dirs)
    t = np.full(n, np.inf)
    which = np.full(n, -1)
    for i, e in enumerate(body.ellipsoids):
        ti = sc._ell_pairs(np.broadcast_to(origin, (n, 3)), dirs, np.broadcast_to(e, (n, 6)))
        nearer = ti < t
        t[nearer] = ti[nearer]
        which[nearer] = i
    on = np.isfinite(t)
    point = np.zeros((n, 3))
    normal = np.zeros((n, 3))
    point[on] = origin + t[on, None] * dirs[on]
    if on.any():
        e = body.ellipsoids[which[on]]
        g = (point[on] - e[:, :3]) / e[:, 3:6] ** 2
        normal[on] = g / np.linalg.norm(g, axis=1, keepdims=True)
    return BodyHits(
        t=t.reshape(height, width),
        point=point.reshape(height, width, 3),
        normal=normal.reshape(height, width, 3),
    )


def body_mask(body: EgoBody, K: np.ndarray, T_ego_cam: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bool (H, W): the pixels of a camera whose ray meets the body before anything else can (the
    body is the nearest surface wherever it is seen)."""
    return np.isfinite(cast_body(body, K, T_ego_cam, width, height).t)
