"""Failure injection for the synthetic world: the seeded schedule and the world/image side effects.

Public: :data:`PATTERNS`, :class:`PlannedInjection`, :func:`plan_injections`, :func:`place_occluder`,
:func:`place_verified_occluder`, :func:`lidar_object_share`, :func:`apply_exposure`, :func:`motion_kernel`,
:func:`apply_motion_blur`, :func:`clipped_share`, :func:`keep_patch_mask`, :func:`patch_region`,
:func:`streak_region`, :func:`fit_weighted_l1`, :func:`identity_is_optimal`, :func:`wrong_depth`,
:func:`lidar_object_view`, :func:`lidar_depth_ratio`, :func:`slot_is_free`, :func:`relocation_slots`,
:func:`relocate`, :data:`MIN_DEPTH_RATIO`, :func:`collapse_counts`, :func:`collapse_slots`,
:func:`far_depth_outliers`, :data:`COLLAPSE_PATTERN`.

The five DVGT failure patterns, each made detectable by the filter's per-image metrics:

* (a) a blank trailer side (real geometry, true depth) that the sim model masks as sky -> overlap
  well below 97 %, normal exposure. The trailer is placed so that it holds at least 15 % of the
  camera's LiDAR pixels (checked with a LiDAR cast; re-placed nearer when something hides it);
* (b) a strongly over- or under-exposed image (>= 40 % clipped pixels) whose model depth is noise
  on patches (mostly where the image is clipped) holding 55-70 % of the LiDAR pixels, part of the
  clipped pixels masked invalid;
* (c) a billboard wall filling much of the view (real geometry, re-placed nearer, down to 3.5 m,
  until it holds about half of the LiDAR pixels) given false relief by the model on a sharp, well
  exposed image;
* (d) strong linear motion blur on the image; the model depth is smeared along the blur direction
  and wrong on streaks along it holding 55-70 % of the LiDAR pixels;
* (e) the LiDAR points that project into the camera removed except in a small patch -> few
  points and tiny uv spread.

Beyond (a)-(e), two failure classes that DVGT's patterns do not name:

* ``collapse``: far-depth model outliers (:func:`far_depth_outliers`): on a patch holding 3-8 % of
  the image's LiDAR pixels the model perceives 300-1500 m; plain ROE fits those leverage points and
  its scale collapses to ~0.01 (the label becomes a flat plane). Images are chosen per scene among
  those the (a)-(e) schedule left clean (:func:`collapse_counts`, :func:`collapse_slots`), so the
  (a)-(e) schedule is unchanged;
* ``ego_body``: the ego vehicle's body in ``CAM_BACK`` (:mod:`labelgen.synthetic.egobody`), on every
  image of that camera; no schedule (it is part of the rig). The (a)-(e) and collapse injections of
  that camera are built and judged on its LiDAR outside the body (what labelgen projects with
  self-masking on, :mod:`labelgen.selfmask`).

(a) and (c) add primitives that exist only around that camera's timestamp (+-0.2 s, less than
the 0.5 s between keyframes, so no other keyframe sees them and the ego never drives into them);
(b) and (d) change the written image; (e) changes LiDAR files. The model side of (a)-(d) is
applied by :mod:`labelgen.depth.sim` from ``truth/<image>.npz``: ``inject_mask`` (the trailer for
(a); the pixels the model gets wrong for (b)-(d)) and ``inject_depth`` (for (b)-(d): the wrong
depth, in metres, that the model perceives there before its own affine distortion).

Why the wrong depth of (b)-(d) is *affine-free* (:func:`wrong_depth`): a multiplicative error
field on the model depth ``d`` puts the corrupted pixels at extreme ``d`` for their LiDAR depth
``l``, i.e. leverage points for the fit ``l = s d + t``; weighted-L1 ROE then trades the clean
pixels' error for theirs and the scale collapses (scale out of bounds -> pattern (e) blamed too),
while the depth metrics can even pass. A real model's structural error is not another scale and
shift of the scene. So the error on a region regresses it towards its own
1/l-weighted median depth (near parts too far, far parts too near: what a model that cannot read
the image does), with the two sides weighted so that the subgradient of the weighted-L1 objective
at the model's own affine stays inside what the clean pixels can hold (:func:`identity_is_optimal`,
an exact test for a convex piecewise-linear objective). The optimum of the whole image then stays
at the model's true scale and shift, and what remains is an error the alignment cannot absorb;
the strength that fails AbsRel / delta1 most clearly under that constraint is chosen. Images
whose LiDAR depths span little (a wall 3 m away) admit only weak such errors, hence the rule below.

**Relocation rule (b)-(d): a failure that cannot make the label wrong is not a failure.** An error
that ROE cannot absorb needs LiDAR depth variety: with all depths within a factor ~1.5 (a camera
facing a wall or a bus 3-5 m away) every balanced error stays below delta1's 25 % and the label is
in fact near-correct. So a (b)-(d) injection is *expressible* on a camera only when

1. the camera's LiDAR depth image (keyframe sweep, z-buffered, see-through removed: what labelgen
   projects) has ``p90 / p10 >= MIN_DEPTH_RATIO`` (:func:`lidar_depth_ratio`; for (c) measured on
   the placement cast with the billboard in place, which must also reach its LiDAR share), and
2. :func:`wrong_depth` finds a balanced error there (``balanced``): an unbalanced one is absorbed
   into ROE's scale, the alignment collapses and the image shows pattern (e), not its own.

When the planned camera is not, the injection moves to the first free slot that is, in a seeded
order (:func:`relocation_slots`: the other cameras of the same keyframe, then those of the other
keyframes of the scene, nearest keyframe first), under the schedule's own constraints
(:func:`slot_is_free`); at most ``MAX_RELOCATION_TRIES`` slots are judged, else it stays where
planned. The pattern counts and the injection share are unchanged and the result is deterministic
per seed. ``injections.json`` records ``lidar_depth_ratio`` and ``expressible`` for every (b)-(d)
image, ``moved_from`` (the planned frame and camera) for a moved one, and ``relocation_tries``
(slot, ratio, share, balanced, verdict per judged slot) for a moved or unplaceable one. Nothing here
reads the filter's thresholds: the rule is a property of the scene and of the error model.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from labelgen.geometry import inv_T, project_points, remove_see_through, transform_points, zbuffer
from labelgen.synthetic import scene as sc
from labelgen.synthetic.rig import CAMERA_CHANNELS, CameraSpec, LidarSpec, lidar_ray_dirs

__all__ = [
    "PATTERNS",
    "PlannedInjection",
    "plan_injections",
    "place_occluder",
    "place_verified_occluder",
    "lidar_object_share",
    "apply_exposure",
    "motion_kernel",
    "apply_motion_blur",
    "clipped_share",
    "keep_patch_mask",
    "patch_region",
    "streak_region",
    "fit_weighted_l1",
    "identity_is_optimal",
    "wrong_depth",
    "lidar_object_view",
    "lidar_depth_ratio",
    "slot_is_free",
    "relocation_slots",
    "relocate",
    "MIN_DEPTH_RATIO",
    "collapse_counts",
    "collapse_slots",
    "far_depth_outliers",
    "COLLAPSE_PATTERN",
]

PATTERNS = ("a", "b", "c", "d", "e")
# Patterns that change the world or the LiDAR and so can disturb the neighbouring cameras.
_WORLD_PATTERNS = {"a", "c", "e"}
# Cameras whose fields of view overlap (nuScenes ring order around the vehicle).
_RING = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")
_NEIGHBOURS = {c: {_RING[(i - 1) % 6], _RING[(i + 1) % 6]} for i, c in enumerate(_RING)}
OCCLUDER_WINDOW_S = 0.2
CLIP_LOW, CLIP_HIGH = 5, 250  # a pixel is "clipped" when all channels are <= 5 or >= 250
# Occluder placement: distances tried in order (m) and the LiDAR pixel share that ends the search.
# (c) needs more: its false relief is on the billboard only, and the depth metrics average over all
# LiDAR pixels.
# (c) stops at 3.5 m: a nearer billboard fills the image with a few coarse print cells (a soft
# image, sharpness below what a "sharp image" means) and leaves little depth range; such a camera
# gets no billboard and the injection moves (relocation rule).
OCCLUDER_DISTANCES_M = {"a": (7.0, 5.5, 4.5, 3.5, 2.8, 2.2), "c": (8.0, 6.5, 5.5, 4.5, 3.5)}
MIN_LIDAR_SHARE = {"a": 0.15, "c": 0.45}
# (b) and (d): share of the camera's LiDAR pixels whose model depth is wrong (drawn per image).
ERROR_SHARE = (0.55, 0.7)
# Strengths of the near-side log error searched for the clearest failure; the far side's log error
# is capped (a factor of 4).
ERROR_GAMMAS = tuple(np.round(np.linspace(0.05, 1.5, 30), 3))
MAX_LOG_ERROR = float(np.log(4.0))
TARGET_ABS_REL, TARGET_DELTA1 = 0.4, 0.5
MIN_SEEN_DEPTH_M = 0.5
# Relocation rule for (b)-(d): the camera's LiDAR depths must span at least this factor (p90 / p10).
# On the 432-image benchmark world the (b)-(d) images that stayed near-correct had ratios <= 1.7 and
# the clearly failing ones >= 2.2.
MIN_DEPTH_RATIO = 2.0
DEPTH_RATIO_PERCENTILES = (10.0, 90.0)
MAX_RELOCATION_TRIES = 12


@dataclass(frozen=True)
class PlannedInjection:
    """One scheduled failure: scene index, keyframe index, camera channel, pattern letter."""

    scene: int
    frame: int
    channel: str
    pattern: str


def plan_injections(seed: int, n_scenes: int, n_samples: int, share: float) -> list[PlannedInjection]:
    """The seeded schedule: ``round(share * images)`` images get exactly one failure each.

    Patterns are balanced (a..e repeated, shuffled). World-changing patterns (a, c, e) never land
    on two overlapping cameras of the same keyframe, so one injection cannot mask another.
    """
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"inject_share must be in [0, 1], got {share}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x1A7EC7]))
    images = [(s, f, c) for s in range(n_scenes) for f in range(n_samples) for c in CAMERA_CHANNELS]
    n_inj = int(round(share * len(images)))
    patterns = [PATTERNS[i % 5] for i in range(n_inj)]
    patterns = [patterns[i] for i in rng.permutation(n_inj)]
    # World patterns first: they carry the placement constraint.
    patterns.sort(key=lambda p: p not in _WORLD_PATTERNS)
    order = [images[i] for i in rng.permutation(len(images))]
    taken: dict[tuple[int, int, str], str] = {}
    out = []
    for pat in patterns:
        for s, f, c in order:
            if not slot_is_free(taken, (s, f, c), pat):
                continue
            taken[(s, f, c)] = pat
            out.append(PlannedInjection(s, f, c, pat))
            break
    out.sort(key=lambda p: (p.scene, p.frame, CAMERA_CHANNELS.index(p.channel)))
    return out


Slot = tuple[int, int, str]  # (scene, keyframe, camera channel)


def slot_is_free(taken: Mapping[Slot, str], slot: Slot, pattern: str) -> bool:
    """Whether ``pattern`` may go to ``slot`` given the injections already ``taken`` (slot -> pattern):
    the image has none, and a world-changing pattern (a, c, e) has no world-changing neighbour on an
    overlapping camera of the same keyframe (one injection must not mask another)."""
    if slot in taken:
        return False
    s, f, c = slot
    return pattern not in _WORLD_PATTERNS or all(taken.get((s, f, nb)) not in _WORLD_PATTERNS for nb in _NEIGHBOURS[c])


def relocation_slots(seed: int, scene: int, frame: int, channel: str, n_samples: int) -> list[Slot]:
    """Where an injection planned on ``(scene, frame, channel)`` may move, in the order to try: the
    other five cameras of the same keyframe (seeded order), then the six cameras of each other
    keyframe of the scene, nearest keyframe first (earlier first on ties), each in a seeded order.
    Deterministic per (seed, slot); the planned slot is not in the list."""
    rng = np.random.default_rng(
        np.random.SeedSequence([int(seed), 0x2E10C, scene, frame, CAMERA_CHANNELS.index(channel)])
    )
    frames = sorted(range(n_samples), key=lambda k: (abs(k - frame), k))
    out: list[Slot] = []
    for k in frames:
        cams = [CAMERA_CHANNELS[i] for i in rng.permutation(len(CAMERA_CHANNELS))]
        out += [(scene, k, c) for c in cams if (k, c) != (frame, channel)]
    return out


def relocate(
    planned: Slot,
    pattern: str,
    taken: Mapping[Slot, str],
    slots: list[Slot],
    expressible: Callable[[Slot], tuple[bool, dict]],
    max_tries: int = MAX_RELOCATION_TRIES,
) -> tuple[Slot | None, list[dict]]:
    """The relocation rule: the first of ``planned``, then the free ``slots`` (:func:`slot_is_free`
    against ``taken`` without ``planned``), on which ``expressible(slot) -> (ok, info)`` holds; at most
    ``max_tries`` slots are judged. Returns ``(slot or None, tries)``, ``tries`` being one record per
    judged slot (``frame_index``, ``camera``, ``expressible`` and ``info``). ``None``: no slot
    qualified (the caller keeps the planned one)."""
    others = {k: v for k, v in taken.items() if k != planned}
    tries: list[dict] = []
    for slot in [planned] + [sl for sl in slots if sl != planned]:
        if len(tries) >= max_tries:
            break
        if slot != planned and not slot_is_free(others, slot, pattern):
            continue
        ok, info = expressible(slot)
        tries.append({"frame_index": int(slot[1]), "camera": slot[2], "expressible": bool(ok), **info})
        if ok:
            return slot, tries
    return None, tries


def lidar_depth_ratio(lidar_depth: np.ndarray) -> float:
    """``p90 / p10`` of a LiDAR depth image's non-zero depths (the relocation rule's measure of depth
    variety; robust to a few see-through or edge returns); 1.0 for fewer than 2 points."""
    d = lidar_depth[lidar_depth > 0]
    if d.size < 2:
        return 1.0
    lo, hi = np.percentile(d.astype(np.float64), DEPTH_RATIO_PERCENTILES)
    return float(hi / max(lo, 1e-9))


def place_occluder(
    world: sc.World,
    pattern: str,
    T_road_cam: np.ndarray,
    time_s: float,
    half_fov_rad: float = np.radians(32.0),
    distance_m: float | None = None,
) -> tuple[int, dict]:
    """Add the trailer (a) or billboard wall (c) in front of a camera; returns (object id, params).

    ``distance_m`` (default 7 m for the trailer, 8 m for the billboard) is measured along the
    camera's horizontal optical axis."""
    axis = T_road_cam[:3, 2].copy()
    axis[2] = 0.0
    axis /= np.linalg.norm(axis)
    window = (time_s - OCCLUDER_WINDOW_S, time_s + OCCLUDER_WINDOW_S)
    if pattern == "a":
        # Trailer: an axis-aligned box whose large face is towards the camera (across the road for
        # the front/back cameras, along it for the side cameras), its near face `dist` away. Its
        # length about spans the camera's horizontal field of view, so that the neighbouring
        # cameras see little of it.
        dist, thick, z0, z1 = distance_m or 7.0, 2.5, 0.9, 4.0
        length = 2.0 * dist * np.tan(half_fov_rad) * 0.9
        centre = T_road_cam[:3, 3] + dist * axis
        if abs(axis[0]) >= abs(axis[1]):
            cx = centre[0] + np.sign(axis[0]) * thick / 2
            lo, hi = [cx - thick / 2, centre[1] - length / 2, z0], [cx + thick / 2, centre[1] + length / 2, z1]
        else:
            cy = centre[1] + np.sign(axis[1]) * thick / 2
            lo, hi = [centre[0] - length / 2, cy - thick / 2, z0], [centre[0] + length / 2, cy + thick / 2, z1]
        obj = sc.add_primitive(
            world, sc.KIND_BOX, np.concatenate([lo, hi]), sc.MAT_TRAILER, (0.62, 0.63, 0.65), window=window
        )
        shape = {"box_min_road": [float(v) for v in lo], "box_max_road": [float(v) for v in hi]}
    elif pattern == "c":
        # Billboard wall: a vertical quad through the point `dist` ahead on the optical axis, turned
        # 65 deg away from facing the camera, so its LiDAR depth varies across the image (a wall
        # square to the camera has nearly constant depth, and any prediction could be aligned to
        # it with scale ~0: then only the scale rule would fire, not abs_rel / delta1).
        dist, half_w, height, turn = distance_m or 8.0, 12.0, 7.0, np.radians(65.0)
        centre = T_road_cam[:3, 3] + dist * axis
        yaw = float(np.arctan2(axis[1], axis[0]) + np.pi / 2 - turn)
        quad = [centre[0], centre[1], height / 2, yaw, half_w, height / 2]
        obj = sc.add_primitive(world, sc.KIND_QUAD, quad, sc.MAT_BILLBOARD, (0.5, 0.5, 0.5), window=window)
        shape = {"quad_road": [float(v) for v in quad]}
    else:
        raise ValueError(f"pattern {pattern!r} places no object")
    params = {
        "object": "trailer" if pattern == "a" else "billboard",
        "distance_m": dist,
        **shape,
        "window_s": [float(window[0]), float(window[1])],
    }
    return obj, params


def lidar_object_share(
    world: sc.World,
    lidar: LidarSpec,
    T_road_lidar: np.ndarray,
    time_s: float,
    cam: CameraSpec,
    T_road_cam: np.ndarray,
    obj: int,
) -> float:
    """Share of the camera's LiDAR pixels (z-buffered, see-through removed, as labelgen projects
    them) whose nearest return hits object ``obj``, for a sweep cast at ``time_s``."""
    return lidar_object_view(world, lidar, T_road_lidar, time_s, cam, T_road_cam, obj)[0]


def lidar_object_view(
    world: sc.World,
    lidar: LidarSpec,
    T_road_lidar: np.ndarray,
    time_s: float,
    cam: CameraSpec,
    T_road_cam: np.ndarray,
    obj: int,
    exclude: np.ndarray | None = None,
) -> tuple[float, np.ndarray]:
    """:func:`lidar_object_share` and the camera's LiDAR depth image of that cast (float32, 0 = none,
    z-buffered and see-through removed), so that the placement can also be judged by its depth range.
    ``exclude`` (H, W bool): pixels whose LiDAR labelgen drops (the ego body, self-masked), left out of
    both the share and the image."""
    dirs_r = lidar_ray_dirs(lidar, 0.0) @ T_road_lidar[:3, :3].T
    origin = T_road_lidar[:3, 3]
    hits = sc.cast_rays(
        world, origin, dirs_r, time_s, max_t=lidar.max_range_m, grid=(len(lidar.elevations_deg), lidar.azimuth_steps)
    )
    ok = np.isfinite(hits.t) & (hits.t >= lidar.min_range_m)
    pts = origin + hits.t[ok, None] * dirs_r[ok]
    u, v, z, idx = project_points(transform_points(inv_T(T_road_cam), pts), cam.K, cam.width, cam.height)
    full = zbuffer(u, v, z, cam.width, cam.height)
    mine = hits.object_id[ok][idx] == obj
    only = zbuffer(u[mine], v[mine], z[mine], cam.width, cam.height)
    kept_depth = remove_see_through(full)
    if exclude is not None:
        kept_depth[exclude] = 0.0
    kept = kept_depth > 0
    # A pixel belongs to the object when the object's nearest return is the pixel's nearest return.
    won = kept & (only > 0) & (only == full)
    return float(won.sum() / max(1, kept.sum())), kept_depth


def place_verified_occluder(
    world: sc.World,
    pattern: str,
    T_road_cam: np.ndarray,
    time_s: float,
    half_fov_rad: float,
    lidar_share,
) -> tuple[int, dict]:
    """:func:`place_occluder` at the distances of ``OCCLUDER_DISTANCES_M[pattern]`` in turn until the
    object holds ``MIN_LIDAR_SHARE[pattern]`` of the camera's LiDAR pixels (``lidar_share(obj)``, e.g.
    :func:`lidar_object_share`); a parked car or a building front nearer than the first distance
    can hide it. Keeps the placement with the largest share if none reaches it. ``params`` gain
    ``placement_tries`` ([distance, share] per try) and ``lidar_share_at_placement``."""
    tries: list[list[float]] = []
    best: tuple[float, float] | None = None
    for dist in OCCLUDER_DISTANCES_M[pattern]:
        obj, params = place_occluder(world, pattern, T_road_cam, time_s, half_fov_rad, distance_m=dist)
        share = float(lidar_share(obj))
        tries.append([dist, share])
        if share >= MIN_LIDAR_SHARE[pattern]:
            return obj, {**params, "placement_tries": tries, "lidar_share_at_placement": share}
        sc.remove_object(world, obj)
        if best is None or share > best[1]:
            best = (dist, share)
    obj, params = place_occluder(world, pattern, T_road_cam, time_s, half_fov_rad, distance_m=best[0])
    return obj, {**params, "placement_tries": tries, "lidar_share_at_placement": best[1]}


def clipped_share(rgb: np.ndarray) -> float:
    """Share of pixels whose channels are all <= 5 (black) or all >= 250 (white)."""
    lo = np.all(rgb <= CLIP_LOW, axis=-1)
    hi = np.all(rgb >= CLIP_HIGH, axis=-1)
    return float(np.mean(lo | hi))


def apply_exposure(rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Pattern (b): over- (gain) or under-exposure (attenuation) with >= 55 % clipped pixels."""
    img = rgb.astype(np.float64)
    if rng.random() < 0.5:
        # Over-exposed: 60 % of the pixels have even their darkest channel pushed past 255.
        ref = np.percentile(img.min(axis=-1), 40)
        gain = 258.0 / max(ref, 1.0)
        mode = "over"
    else:
        ref = np.percentile(img.max(axis=-1), 60)
        gain = 3.0 / max(ref, 1.0)
        mode = "under"
    out = np.clip(np.rint(img * gain), 0, 255).astype(np.uint8)
    return out, {"mode": mode, "gain": float(gain), "clipped_share": clipped_share(out)}


def motion_kernel(length_px: int, angle_deg: float) -> np.ndarray:
    """A normalised linear blur kernel (length_px x length_px, odd) along ``angle_deg``."""
    size = int(length_px) | 1
    k = np.zeros((size, size), np.float32)
    c = size // 2
    a = np.radians(angle_deg)
    # A thick (anti-aliased) line: sample the segment densely and splat into the kernel.
    s = np.linspace(-c, c, 4 * size)
    x, y = c + s * np.cos(a), c + s * np.sin(a)
    np.add.at(k, (np.clip(np.rint(y), 0, size - 1).astype(int), np.clip(np.rint(x), 0, size - 1).astype(int)), 1.0)
    return k / k.sum()


def apply_motion_blur(rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Pattern (d): a strong linear motion blur (about 7 % of the image width)."""
    length = int(round(0.07 * rgb.shape[1])) | 1
    angle = float(rng.uniform(-20.0, 20.0) + (90.0 if rng.random() < 0.2 else 0.0))
    k = motion_kernel(length, angle)
    out = cv2.filter2D(rgb, -1, k, borderType=cv2.BORDER_REFLECT)
    return out, {"kernel_px": length, "angle_deg": angle}


def keep_patch_mask(u: np.ndarray, v: np.ndarray, patch: tuple[float, float, float, float]) -> np.ndarray:
    """Which projected points fall inside the pixel rectangle ``(u0, v0, u1, v1)``."""
    u0, v0, u1, v1 = patch
    return (u >= u0) & (u < u1) & (v >= v0) & (v < v1)


def _lidar_quantile_mask(score: np.ndarray, lidar_px: np.ndarray, share: float) -> np.ndarray:
    """Pixels whose ``score`` is above the value that puts ``share`` of the LiDAR pixels above it."""
    vals = score[lidar_px]
    if vals.size == 0:
        return score > np.quantile(score, 1.0 - share)
    return score > np.quantile(vals, 1.0 - share)


def patch_region(
    rgb: np.ndarray, valid: np.ndarray, lidar_px: np.ndarray, share: float, rng: np.random.Generator, block_px: int
) -> np.ndarray:
    """Pattern (b): square patches of ``block_px`` holding about ``share`` of the LiDAR pixels,
    clipped parts of the image first (where the model sees nothing), in random order."""
    h, w = valid.shape
    gh, gw = -(-h // block_px), -(-w // block_px)
    pad = np.zeros((gh * block_px, gw * block_px))
    lo = np.all(rgb <= CLIP_LOW, axis=-1)
    hi = np.all(rgb >= CLIP_HIGH, axis=-1)
    pad[:h, :w] = lo | hi
    clipped = pad.reshape(gh, block_px, gw, block_px).mean(axis=(1, 3))
    score = clipped + 0.5 * rng.random((gh, gw))
    full = np.repeat(np.repeat(score, block_px, axis=0), block_px, axis=1)[:h, :w]
    return _lidar_quantile_mask(full, lidar_px, share) & valid


def _streak_field(shape: tuple[int, int], angle_deg: float, length_px: int, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean unit-std noise smeared along ``angle_deg``: streaks ``length_px`` long, ~8 px wide."""
    h, w = shape
    f = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 3.0)
    f = cv2.filter2D(f, -1, motion_kernel(length_px, angle_deg), borderType=cv2.BORDER_REFLECT)
    return (f - f.mean()) / max(float(f.std()), 1e-12)


def streak_region(
    valid: np.ndarray, lidar_px: np.ndarray, share: float, rng: np.random.Generator, angle_deg: float, length_px: int
) -> np.ndarray:
    """Pattern (d): streaks along the blur direction holding about ``share`` of the LiDAR pixels."""
    return _lidar_quantile_mask(_streak_field(valid.shape, angle_deg, length_px, rng), lidar_px, share) & valid


def _weighted_median(r: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(r, kind="stable")
    cw = np.cumsum(w[order])
    return float(r[order][np.searchsorted(cw, 0.5 * cw[-1])])


def fit_weighted_l1(x: np.ndarray, y: np.ndarray, iters: int = 200) -> tuple[float, float]:
    """``argmin_{a >= 0, b} sum_i |a x_i + b - y_i| / y_i`` (``y > 0``).

    The profile ``f(a) = min_b F(a, b)`` is convex (partial minimum of a jointly convex function)
    and ``b*(a)`` is a weighted median, so a golden-section search over ``a`` converges to the
    optimum (to ~1e-12 of the bracket after 200 steps). Written here, not taken from
    :mod:`labelgen.align`, so that the synthetic truth does not depend on the code it tests.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    w = 1.0 / y

    def profile(a: float) -> tuple[float, float]:
        b = _weighted_median(y - a * x, w)
        return float(np.sum(w * np.abs(a * x + b - y))), b

    lo, hi = 0.0, 10.0 * float(np.median(y)) / max(float(np.median(x)), 1e-9)
    g = (np.sqrt(5.0) - 1.0) / 2.0
    c, d = hi - g * (hi - lo), lo + g * (hi - lo)
    fc, fd = profile(c)[0], profile(d)[0]
    for _ in range(iters):
        if fc <= fd:
            hi, d, fd = d, c, fc
            c = hi - g * (hi - lo)
            fc = profile(c)[0]
        else:
            lo, c, fc = c, d, fd
            d = lo + g * (hi - lo)
            fd = profile(d)[0]
    a = 0.5 * (lo + hi)
    return a, profile(a)[1]


def _smooth_noise(shape: tuple[int, int], cells: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    coarse = rng.normal(0.0, 1.0, cells).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def _smear_depth(depth: np.ndarray, valid: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Depth smeared with ``kernel`` in inverse depth (how a model blends a near edge into the
    background), normalised over valid pixels; 0 where invalid."""
    disp = np.where(valid, 1.0 / np.maximum(depth, 1e-6), 0.0).astype(np.float32)
    num = cv2.filter2D(disp, -1, kernel, borderType=cv2.BORDER_REFLECT)
    den = cv2.filter2D(valid.astype(np.float32), -1, kernel, borderType=cv2.BORDER_REFLECT)
    sm = num / np.maximum(den, 1e-6)
    return np.where(valid & (sm > 0), 1.0 / np.maximum(sm, 1e-6), 0.0).astype(np.float32)


def _balance_far_gain(m_far: np.ndarray, target: float, cap: float) -> float | None:
    """Gain ``alpha`` with ``sum exp(min(alpha m_far, cap)) = target`` (bisection; the left side
    grows with alpha); ``None`` when no alpha >= 0 reaches it."""
    n = m_far.size
    if n == 0 or target < n or target > n * np.exp(cap):
        return None
    lo, hi = 0.0, float(cap / max(float(m_far.min()), 1e-9))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.sum(np.exp(np.minimum(mid * m_far, cap))) < target else (lo, mid)
    return 0.5 * (lo + hi)


_DIRECTIONS = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)


class _IdentityTest:
    """:func:`identity_is_optimal` for many predictions that share the LiDAR depths and the clean
    points (the error search of :func:`wrong_depth`): the clean part ``sum_clean |g_i . u|`` over the
    720 directions is computed once, and the other points' part is linear in ``u``, so each call
    costs O(N) instead of O(720 N)."""

    def __init__(self, lidar: np.ndarray, clean: np.ndarray, clean_pred: np.ndarray, margin: float) -> None:
        y = np.asarray(lidar, np.float64)
        self.clean = np.asarray(clean, bool)
        self.inv_y = 1.0 / y[~self.clean]
        self.y_other = y[~self.clean]
        # Directions in (a, b) scaled so that both components move residuals by similar amounts.
        self.scale_b = float(np.median(y))
        self.cos, self.sin = np.cos(_DIRECTIONS), np.sin(_DIRECTIONS)
        yc = y[self.clean]
        xc = np.asarray(clean_pred, np.float64)
        du = self.cos[None, :] * (xc / yc)[:, None] + self.sin[None, :] * (self.scale_b / yc)[:, None]
        self.clean_part = np.abs(du).sum(axis=0)
        self.margin = float(margin)

    def __call__(self, pred_other: np.ndarray) -> bool:
        x = np.asarray(pred_other, np.float64)
        sign = np.sign(x - self.y_other)
        # sum_other sign_i g_i . u = cos * sum(sign x / y) + sin * scale_b * sum(sign / y).
        a = float(np.sum(sign * x * self.inv_y))
        b = self.scale_b * float(np.sum(sign * self.inv_y))
        other = self.cos * a + self.sin * b
        return bool(np.all(self.clean_part + other >= self.margin * self.clean_part))


def identity_is_optimal(pred: np.ndarray, lidar: np.ndarray, clean: np.ndarray, margin: float = 0.05) -> bool:
    """Whether ``(a, b) = (1, 0)`` minimises ``sum_i |a x_i + b - l_i| / l_i`` with room to spare.

    ``pred`` = x (the depth the model perceives, in metres), ``lidar`` = l, ``clean`` marks the
    points whose residual is ~0 (they resist any move like ``|.|``); the other points push with the
    sign of their residual. The objective is convex, so the identity is the optimum iff its
    directional derivative ``sum_clean |g_i . u| + sum_other sign_i g_i . u`` (``g_i = (x_i, 1) / l_i``)
    is >= 0 in every direction ``u``; it is checked on 720 directions and must be at least
    ``margin`` times the clean part (the model's own 1 % noise must not tip it)."""
    x = np.asarray(pred, np.float64)
    clean = np.asarray(clean, bool)
    return _IdentityTest(lidar, clean, x[clean], margin)(x[~clean])


def wrong_depth(
    pattern: str,
    depth: np.ndarray,
    lidar_depth: np.ndarray,
    rgb: np.ndarray,
    rng: np.random.Generator,
    region: np.ndarray | None = None,
    blur: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The model side of (b), (c), (d): ``(region, seen_depth, invalid, info)``.

    ``depth`` is the true z-depth (0 = sky), ``lidar_depth`` the camera's LiDAR depth image as
    labelgen projects it, ``rgb`` the written image; ``region`` is the billboard mask for (c) and
    ``blur`` the (d) image kernel (``kernel_px``, ``angle_deg``). ``seen_depth`` (metres, 0 outside
    the region) is the depth the model perceives on ``region`` instead of the truth
    ``D * exp(e)``. The log error ``e`` regresses the region towards its own typical depth ``p``
    (as a model that cannot read the image does): ``e = -sign(log(D / p)) * m`` with a
    pattern-specific magnitude ``m = sigma * (0.5 + |g|)``:

    * (b) g = N(0, 1) per patch of ~W/30 px (x0.9) plus per-pixel noise (x0.45): stochastic depth;
      and on a third of the patches the model marks the fully clipped pixels invalid (``invalid``;
      a real model's mask drops blown-out or crushed regions), which lowers the overlap;
    * (c) g a smooth random relief over the billboard (unit std on it);
    * (d) g streaks along the blur direction, plus the change that smearing the depth (in
      inverse depth, 3x the image kernel) along the blur direction makes.

    ``m`` lies in [1, 1.5] (errors of similar size are what a balanced error can make fail delta1
    most). ``p`` is the 1/l-weighted median of the region's LiDAR depths, which balances the shift
    component of the region's subgradient (sum of sign/l). For each near-side strength ``gamma`` in
    ``ERROR_GAMMAS`` the far side gets the gain that also balances the scale component (sum of
    sign * d/l), and larger gains; a candidate is kept only if :func:`identity_is_optimal` holds for
    the whole image's LiDAR pixels (the clean pixels absorb what the region leaves unbalanced), and
    the kept one that fails AbsRel (vs ``TARGET_ABS_REL``) / delta1 (vs ``TARGET_DELTA1``) most
    clearly wins. ``info`` has the region's LiDAR pixel share, the chosen gamma and gain, the pivot,
    the expected metrics, ``balanced`` (false when no candidate passed: then an unbalanced error is
    written) and the weighted-L1 affine fit of the whole image (:func:`fit_weighted_l1`,
    independent of labelgen.align), which should be close to the identity.
    """
    valid = depth > 0
    lid_px = (lidar_depth > 0) & valid
    h, w = depth.shape
    extra = np.zeros((h, w))
    invalid = np.zeros((h, w), bool)
    if pattern == "b":
        share = float(rng.uniform(*ERROR_SHARE))
        block = max(8, int(round(w / 30)))
        region = patch_region(rgb, valid, lid_px, share, rng, block)
        gh, gw = -(-h // block), -(-w // block)
        coarse = np.repeat(np.repeat(rng.normal(0.0, 1.0, (gh, gw)), block, axis=0), block, axis=1)[:h, :w]
        g = 0.9 * coarse + 0.45 * rng.normal(0.0, 1.0, (h, w))
        drop = np.repeat(np.repeat(rng.random((gh, gw)) < 1.0 / 3.0, block, axis=0), block, axis=1)[:h, :w]
        clipped = np.all(rgb <= CLIP_LOW, axis=-1) | np.all(rgb >= CLIP_HIGH, axis=-1)
        invalid = region & drop & clipped
        region = region & ~invalid
    elif pattern == "c":
        if region is None:
            raise ValueError("pattern (c) needs the billboard mask as region")
        region = region & valid
        g = _smooth_noise((h, w), (6, 10), rng).astype(np.float64)
        on = g[region]
        g = (g - on.mean()) / max(float(on.std()), 1e-12) if on.size else g
    elif pattern == "d":
        if blur is None:
            raise ValueError("pattern (d) needs the image's blur kernel (kernel_px, angle_deg)")
        length = 3 * int(blur["kernel_px"])
        angle = float(blur["angle_deg"])
        share = float(rng.uniform(*ERROR_SHARE))
        region = streak_region(valid, lid_px, share, rng, angle, length)
        g = _streak_field((h, w), angle, length, rng).astype(np.float64)
        smeared = _smear_depth(depth, valid, motion_kernel(length, angle)).astype(np.float64)
        ok = smeared > 0
        extra = np.where(ok, np.abs(np.log(np.where(ok, smeared, 1.0) / np.maximum(depth, 1e-6))), 0.0)
    else:
        raise ValueError(f"pattern {pattern!r} has no model-side depth error")
    # The alignment and the metrics see only the pixels the model keeps valid.
    lid_px &= ~invalid
    sel = region & lid_px
    l_all = lidar_depth[lid_px].astype(np.float64)
    n_lid = max(1, int(((lidar_depth > 0) & valid).sum()))
    info: dict = {
        "region_lidar_share": float(sel.sum() / n_lid),
        "invalid_lidar_share": float((invalid & (lidar_depth > 0)).sum() / n_lid),
    }
    l_reg = lidar_depth[sel].astype(np.float64)
    if l_reg.size == 0:  # the region holds no LiDAR pixel: nothing to balance against
        pivot = float(np.median(depth[region])) if region.any() else 1.0
    else:
        pivot = _weighted_median(l_reg, 1.0 / l_reg)
    # Side of the pivot: on LiDAR pixels from the LiDAR depth (what the alignment sees), else the truth.
    ref = np.where(lid_px, lidar_depth, depth).astype(np.float64)
    far_side = ref < pivot  # nearer than the pivot -> the model puts it too far
    # Magnitudes in [1, 1.5] (x gamma): errors of similar size everywhere are the most that a balanced
    # error can make fail delta1; the pattern's texture g (and the smear for (d)) modulates them.
    m = 1.0 + 0.5 * np.tanh(np.abs(g) + extra)
    m_far, m_near = m[sel & far_side], m[sel & ~far_side]
    best: tuple[float, np.ndarray, dict] | None = None
    l_lid = lidar_depth[lid_px].astype(np.float64)
    d_lid = depth[lid_px].astype(np.float64)
    # Pixels outside the region whose truth and LiDAR disagree (depth edges) push like outliers.
    clean_lid = ~region[lid_px] & (np.abs(d_lid - l_lid) <= 0.02 * l_lid)
    # The search runs on the LiDAR pixels only (all that the alignment and the metrics see); the
    # full-image depth is built once, for the winner.
    test = _IdentityTest(l_lid, clean_lid, d_lid[clean_lid], margin=0.05)
    reg_l, far_l, m_l = region[lid_px], far_side[lid_px], m[lid_px]
    for gamma in ERROR_GAMMAS:
        # Near side: log error -gamma m; far side: the gain that balances the scale component,
        # then larger gains as long as the clean pixels still hold the alignment at the identity.
        gain0 = _balance_far_gain(m_far, float(np.sum(np.exp(-gamma * m_near))), MAX_LOG_ERROR)
        for gain in sorted({gain0 or 0.0, *(gamma * f for f in (0.5, 1.0, 1.5, 2.0))}):
            e_l = np.where(far_l, np.minimum(gain * m_l, MAX_LOG_ERROR), -gamma * m_l)
            pred = np.where(reg_l, np.maximum(d_lid * np.exp(e_l), MIN_SEEN_DEPTH_M), d_lid)
            if not test(pred[~clean_lid]):
                continue
            # What labelgen will measure when the alignment finds the model's true affine.
            abs_rel = float(np.mean(np.abs(pred - l_all) / l_all))
            delta1 = float(np.mean(np.maximum(pred / l_all, l_all / pred) < 1.25))
            score = max(abs_rel / TARGET_ABS_REL, (1.0 - delta1) / (1.0 - TARGET_DELTA1))
            stats = {"gamma": float(gamma), "far_gain": float(gain), "expected_abs_rel": abs_rel}
            stats["expected_delta1"] = delta1
            if best is None or score > best[0]:
                best = (score, (float(gamma), float(gain)), stats)
    if best is None:  # no balanced error exists (e.g. no LiDAR on the region): plain noise, unbalanced
        e = -np.sign(np.log(np.maximum(ref, 1e-6) / pivot)) * m
        seen = np.where(region, np.maximum(depth * np.exp(e), MIN_SEEN_DEPTH_M), 0.0)
        info["balanced"] = False
    else:
        gamma, gain = best[1]
        e = np.where(far_side, np.minimum(gain * m, MAX_LOG_ERROR), -gamma * m)
        seen = np.where(region, np.maximum(depth * np.exp(e), MIN_SEEN_DEPTH_M), 0.0)
        info.update(best[2], balanced=True)
    info["pivot_m"] = pivot
    if l_all.size >= 2:
        # Independent check that the balance holds: the whole image's weighted-L1 fit ~ identity.
        a, b = fit_weighted_l1(np.where(region, seen, depth)[lid_px], l_all)
        info["image_fit"] = [float(a), float(b)]
    return region, seen.astype(np.float32), invalid, info


# --- far-depth model outliers ("collapse") -------------------------------------------------------

# Share of an image's LiDAR pixels on which the model perceives a far depth, and that depth (m).
COLLAPSE_LIDAR_SHARE = (0.03, 0.08)
COLLAPSE_DEPTH_M = (300.0, 1500.0)
# The plain weighted-L1 fit of the whole image must end below this scale (the model's own scale is
# 0.8-1.2): a collapsed alignment, whose label is a near-flat plane at about the median LiDAR depth.
COLLAPSE_MAX_SCALE = 0.05
COLLAPSE_PATTERN = "collapse"


def collapse_counts(seed: int, n_scenes: int, n_samples: int, share: float) -> list[int]:
    """How many images of each scene get far-depth outliers: ``round(share * images)`` in all, on
    images drawn uniformly (seeded); the slots themselves are chosen per scene by
    :func:`collapse_slots` among the images that the (a)-(e) schedule left clean."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"collapse_share must be in [0, 1], got {share}")
    n_img = n_scenes * n_samples * len(CAMERA_CHANNELS)
    n = int(round(share * n_img))
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC011A])) if n else None
    counts = [0] * n_scenes
    for i in rng.permutation(n_img)[:n] if rng is not None else []:
        counts[int(i) // (n_samples * len(CAMERA_CHANNELS))] += 1
    return counts


def collapse_slots(seed: int, scene: int, n_samples: int, count: int, taken) -> list[tuple[int, str]]:
    """``count`` (keyframe, camera) slots of a scene for far-depth outliers, in a seeded order, among
    those not in ``taken`` (the images with an (a)-(e) failure, where they finally landed): one
    failure per image, and the (a)-(e) schedule is left exactly as it was."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC011B, scene]))
    slots = [(k, c) for k in range(n_samples) for c in CAMERA_CHANNELS]
    free = [slots[i] for i in rng.permutation(len(slots)) if slots[i] not in taken]
    return sorted(free[:count], key=lambda sl: (sl[0], CAMERA_CHANNELS.index(sl[1])))


def far_depth_outliers(
    depth: np.ndarray, lidar_depth: np.ndarray, rng: np.random.Generator, exclude: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, dict]:
    """The model side of the collapse pattern: ``(region, seen_depth, info)``.

    A patch of the scene (an ellipse around a random LiDAR pixel, grown until it holds a share drawn
    from ``COLLAPSE_LIDAR_SHARE`` of the image's LiDAR pixels) where the model perceives a far depth
    (drawn from ``COLLAPSE_DEPTH_M``, with a smooth +-10 % variation), as a model does that reads a
    bright wall or a window as sky at the far plane but keeps it valid. ``lidar_depth`` is the
    camera's LiDAR depth image as labelgen sees it; ``exclude`` marks pixels never chosen (the ego
    body). The grossly wrong far depths are leverage points of the weighted-L1 fit
    ``min sum |s d + t - l| / l``: fitting them costs the clean pixels less than leaving them, so plain
    ROE's scale goes to ~``l / d_far`` (about 0.01) and the label becomes a near-flat plane. The region
    grows (up to twice the drawn share, never beyond ``COLLAPSE_LIDAR_SHARE[1]``) until the independent
    fit of :func:`fit_weighted_l1` falls below ``COLLAPSE_MAX_SCALE``; ``info`` records the share, the
    far depth, that fit and ``collapsed``."""
    h, w = depth.shape
    valid = depth > 0
    if exclude is not None:
        valid &= ~exclude
    lid = (lidar_depth > 0) & valid
    n_lid = int(lid.sum())
    share = float(rng.uniform(*COLLAPSE_LIDAR_SHARE))
    far = float(rng.uniform(*COLLAPSE_DEPTH_M))
    aspect = float(rng.uniform(0.6, 1.6))
    ys, xs = np.nonzero(lid)
    if n_lid < 10:
        seen = np.zeros((h, w), np.float32)
        return np.zeros((h, w), bool), seen, {"region_lidar_share": 0.0, "far_depth_m": far, "collapsed": False}
    pick = int(rng.integers(n_lid))
    cy, cx = float(ys[pick]), float(xs[pick])
    yy, xx = np.mgrid[0:h, 0:w]
    dist = np.hypot((xx - cx) / aspect, (yy - cy) * aspect)
    seen_far = far * (1.0 + 0.1 * np.tanh(_smooth_noise((h, w), (4, 6), rng).astype(np.float64)))
    d_lid = np.sort(dist[lid])
    l_all = lidar_depth[lid].astype(np.float64)
    info: dict = {"far_depth_m": far, "centre_px": [cx, cy], "aspect": aspect}
    target = share
    while True:
        n_in = max(1, int(np.ceil(target * n_lid)))
        radius = float(d_lid[min(n_in, n_lid) - 1])
        region = valid & (dist <= radius)
        x = np.where(region, seen_far, depth)[lid]
        a, b = fit_weighted_l1(x, l_all)
        got = float((region & lid).sum() / n_lid)
        if a < COLLAPSE_MAX_SCALE or target >= min(2.0 * share, COLLAPSE_LIDAR_SHARE[1]):
            break
        target = min(target * 1.25, 2.0 * share, COLLAPSE_LIDAR_SHARE[1])
    seen = np.where(region, seen_far, 0.0).astype(np.float32)
    info.update(
        region_lidar_share=got,
        drawn_share=share,
        radius_px=radius,
        image_share=float(region.mean()),
        expected_fit=[float(a), float(b)],
        collapsed=bool(a < COLLAPSE_MAX_SCALE),
    )
    return region, seen, info
