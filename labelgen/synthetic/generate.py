"""Generate a synthetic driving dataset in the nuScenes layout, with its ground truth.

Public: :func:`generate_world`, :func:`world_parameters`, :func:`existing_world_parameters`, :class:`WorldInfo`.

Output (``OUT/world/``): ``v1.0-mini/*.json``, ``samples/``, ``sweeps/``, ``maps/`` as nuScenes,
plus ``truth/``: ``<image stem>.npz`` (``depth``: float32 camera z-depth in metres, 0 = sky; and
``inject_mask`` for injected images: the trailer of (a), the pixels the model gets wrong for (b)-(d);
``inject_depth`` for (b)-(d): the wrong depth the model perceives there; ``inject_invalid`` for (b):
pixels the model masks; ``inject_mask`` / ``inject_depth`` of a ``collapse`` image: the patch where the
model perceives a far depth, and that depth), ``egomask_<scene>_<camera>.png`` (the true ego-body
region of a camera that sees the body, 255 = body; :mod:`labelgen.synthetic.egobody`), ``world.json``
(seed, parameters, per-scene ego trajectory and ``ego_body``: its ego-frame shapes, paint and the
cameras that see it) and ``injections.json`` (one record per image with a failure, where it finally
landed: a (b)-(d) injection planned on a camera with too little LiDAR depth range is moved by the
relocation rule of :mod:`labelgen.synthetic.inject` and records ``moved_from``). ``pattern`` is one
of ``a``-``e``, ``collapse`` (far-depth model outliers, on images the (a)-(e) schedule left clean)
or ``ego_body`` (an image of a camera that sees the body and has no other failure); every record of
an image that shows the body also has ``ego_body`` (``mask_path``, ``image_share``,
``lidar_pixels_on_body``, ``lidar_pixel_share``: the share of the image's projected LiDAR pixels
that land on the body). Keyframes are at 2 Hz,
with ``sweeps_between`` LiDAR sweeps between consecutive keyframes (``sample_data.prev/next``).
The world is written to a temporary folder and renamed, so ``OUT/world`` is always complete.
"""

from __future__ import annotations

import inspect
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from labelgen.geometry import inv_T, project_points, remove_see_through, transform_points, zbuffer
from labelgen.synthetic import inject as inj
from labelgen.synthetic import scene as sc
from labelgen.synthetic.egobody import EgoBody, body_mask, make_ego_body
from labelgen.synthetic.lidar import cast_sweep, points_to_bin
from labelgen.synthetic.render import encode_jpeg, render_camera
from labelgen.synthetic.rig import CAMERA_CHANNELS, LIDAR_CHANNEL, make_cameras, make_lidar
from labelgen.synthetic.writer import NuScenesWriter, token, write_npz

__all__ = ["generate_world", "world_parameters", "existing_world_parameters", "WorldInfo"]

KEYFRAME_INTERVAL_US = 500_000
BASE_TIMESTAMP_US = 1_704_110_400_000_000  # 2024-01-01 12:00:00 UTC
VERSION = "v1.0-mini"


@dataclass
class WorldInfo:
    """What :func:`generate_world` wrote: the dataset ``root`` (``OUT/world``), table ``version``,
    scene names, counts, the injection records and the wall time it took."""

    root: Path
    version: str
    scenes: list[str]
    images: int
    lidar_sweeps: int
    injections: list[dict] = field(default_factory=list)
    elapsed_s: float = 0.0


def _seq(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) for k in key]))


def _sparse_depth(points_road: np.ndarray, T_road_cam: np.ndarray, cam) -> np.ndarray:
    """labelgen's LiDAR depth image (projection, z-buffer, see-through removal) of road-frame points."""
    u, v, z, _ = project_points(transform_points(inv_T(T_road_cam), points_road), cam.K, cam.width, cam.height)
    return remove_see_through(zbuffer(u, v, z, cam.width, cam.height))


def body_mask_path(scene_name: str, channel: str) -> str:
    """Where the true ego-body mask of a camera of a scene is written, relative to the world root."""
    return f"truth/egomask_{scene_name}_{channel}.png"


def encode_mask_png(mask: np.ndarray) -> bytes:
    """A bool (H, W) mask as an 8-bit PNG (255 = inside)."""
    ok, buf = cv2.imencode(".png", np.where(mask, 255, 0).astype(np.uint8))
    if not ok:
        raise RuntimeError("OpenCV could not encode a mask PNG")
    return buf.tobytes()


def world_parameters(**arguments: Any) -> dict:
    """The generator's arguments as ``truth/world.json`` records them (``seed`` and ``parameters``):
    equal parameters, the same world bytes. ``arguments``: keywords of :func:`generate_world` (its
    defaults, the one copy of them, for the rest; ``out_dir`` and ``progress`` change no byte and are
    not recorded)."""
    bound = inspect.signature(generate_world).bind(None, **arguments)
    bound.apply_defaults()
    a = bound.arguments
    return {
        "seed": int(a["seed"]),
        "parameters": {
            "scenes": int(a["scenes"]),
            "samples": int(a["samples"]),
            "width": int(a["width"]),
            "height": int(a["height"]),
            "inject": bool(a["inject"]),
            "inject_share": float(a["inject_share"]),
            "sweeps_between": int(a["sweeps_between"]),
            "jpeg_quality": int(a["jpeg_quality"]),
            "ego_body": bool(a["inject"] if a["ego_body"] is None else a["ego_body"]),
            "collapse_share": float(a["collapse_share"]),
            "keyframe_interval_us": KEYFRAME_INTERVAL_US,
            "version": VERSION,
        },
    }


def existing_world_parameters(out_dir: str | Path) -> dict | None:
    """``seed`` and ``parameters`` of the world this generator wrote under ``out_dir/world`` (as
    :func:`world_parameters` gives them), or ``None`` when there is none or it was not written by the
    generator (no readable ``truth/world.json``)."""
    try:
        recorded = json.loads((Path(out_dir) / "world" / "truth" / "world.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(recorded, dict) or recorded.get("generator") != "labelgen.synthetic":
        return None
    return {"seed": recorded.get("seed"), "parameters": recorded.get("parameters")}


def generate_world(
    out_dir: str | Path,
    scenes: int = 2,
    samples: int = 4,
    seed: int = 0,
    width: int = 480,
    height: int = 270,
    inject: bool = True,
    inject_share: float = 0.3,
    sweeps_between: int = 4,
    jpeg_quality: int = 95,
    ego_body: bool | None = None,
    collapse_share: float = 0.05,
    progress: bool = False,
) -> WorldInfo:
    """Write a synthetic nuScenes-layout dataset with ground truth under ``out_dir/world``.

    ``scenes`` scenes of ``samples`` 2 Hz keyframes each, six cameras of ``width`` x ``height``
    and a 32-beam LiDAR (``sweeps_between`` intermediate sweeps between keyframes). With
    ``inject``, a share ``inject_share`` of the images gets one failure pattern (a)-(e) each, and a
    share ``collapse_share`` of the remaining images far-depth model outliers (pattern ``collapse``);
    ``ego_body`` (default: ``inject``) puts the ego vehicle's body into ``CAM_BACK``
    (:mod:`labelgen.synthetic.egobody`). Same arguments give the same bytes (they are recorded in
    ``truth/world.json``, see :func:`world_parameters`). An existing ``out_dir/world`` written by this
    function is replaced; any other existing folder there is an error. ``progress``: a tqdm bar on
    stderr over the images as they are rendered, with an ETA.
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    if scenes < 1 or samples < 1:
        raise ValueError(f"need at least one scene and one sample per scene, got scenes={scenes}, samples={samples}")
    if width < 32 or height < 32:
        raise ValueError(f"image size {width}x{height} is too small (min 32x32)")
    if sweeps_between < 0:
        raise ValueError(f"sweeps_between must be >= 0, got {sweeps_between}")
    out = Path(out_dir)
    final = out / "world"
    if final.exists() and not (final / "truth" / "world.json").is_file():
        raise FileExistsError(
            f"{final} exists and was not written by the synthetic generator (no truth/world.json); "
            "choose another output folder or remove it"
        )
    tmp = out / "world.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)

    plan = inj.plan_injections(seed, scenes, samples, inject_share) if inject else []
    n_collapse = inj.collapse_counts(seed, scenes, samples, collapse_share) if inject else [0] * scenes
    with_body = inject if ego_body is None else bool(ego_body)
    writer = NuScenesWriter(tmp, seed, VERSION)
    writer.sensor(LIDAR_CHANNEL, "lidar")
    for ch in CAMERA_CHANNELS:
        writer.sensor(ch, "camera")
    world_json: dict = {
        "generator": "labelgen.synthetic",
        **world_parameters(
            scenes=scenes,
            samples=samples,
            seed=seed,
            width=width,
            height=height,
            inject=inject,
            inject_share=inject_share,
            sweeps_between=sweeps_between,
            jpeg_quality=jpeg_quality,
            ego_body=with_body,
            collapse_share=collapse_share,
        ),
        "scenes": [],
    }
    injections: list[dict] = []
    log_tokens = []
    n_images = n_sweeps = 0
    # Rendering the camera images is most of the time (LiDAR casting the rest), so the bar counts them.
    bar = tqdm(
        total=scenes * samples * len(CAMERA_CHANNELS),
        desc="world",
        unit="image",
        disable=not progress,
        dynamic_ncols=True,
    )
    for s in range(scenes):
        bar.set_postfix_str(f"scene {s + 1}/{scenes}")
        info = _generate_scene(
            writer,
            s,
            seed,
            samples,
            width,
            height,
            sweeps_between,
            jpeg_quality,
            [p for p in plan if p.scene == s],
            injections,
            with_body,
            n_collapse[s],
            lambda: bar.update(1),
        )
        world_json["scenes"].append(info)
        log_tokens.append(info["log_token"])
        n_images += samples * len(CAMERA_CHANNELS)
        n_sweeps += info["lidar_sweeps"]
    bar.close()
    writer.map_mask(log_tokens)
    writer.finish()
    truth = tmp / "truth"
    truth.mkdir(exist_ok=True)
    (truth / "world.json").write_text(json.dumps(world_json, indent=1) + "\n")
    (truth / "injections.json").write_text(json.dumps(injections, indent=1) + "\n")
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return WorldInfo(
        root=final,
        version=VERSION,
        scenes=[sc_["name"] for sc_ in world_json["scenes"]],
        images=n_images,
        lidar_sweeps=n_sweeps,
        injections=injections,
        elapsed_s=time.perf_counter() - t_start,
    )


def _generate_scene(
    writer: NuScenesWriter,
    s: int,
    seed: int,
    samples: int,
    width: int,
    height: int,
    sweeps_between: int,
    jpeg_quality: int,
    plan: list[inj.PlannedInjection],
    injections: list[dict],
    with_body: bool = False,
    n_collapse: int = 0,
    image_rendered: Callable[[], object] | None = None,
) -> dict:
    """Write one scene; ``image_rendered()`` is called once per camera image, when it is first rendered."""
    name = f"synth-{s:04d}"
    rng = _seq(seed, s, 1)
    scene_seed = int(np.random.SeedSequence([int(seed), s]).generate_state(1)[0])
    world = sc.build_world(scene_seed, (samples - 1) * 0.5 + 0.5)
    cams = make_cameras(width, height, rng)
    lidar = make_lidar(rng)
    # The ego body is part of the rig: its own seeded stream, so the other draws are unchanged.
    body: EgoBody | None = make_ego_body(cams, _seq(seed, s, 7)) if with_body else None
    body_masks = {}
    if body is not None:
        for c in cams:
            m = body_mask(body, c.K, c.T_ego_cam, width, height)
            if m.any():
                body_masks[c.channel] = m

    def body_on(ci: int) -> EgoBody | None:
        """The body, for a camera that sees it (the others need no body cast)."""
        return body if cams[ci].channel in body_masks else None

    def visible(ci: int, lidar_depth: np.ndarray) -> np.ndarray:
        """The camera's LiDAR depth image without the pixels on the ego body (what labelgen keeps
        with self-masking on); the (a)-(e) and collapse injections are built and judged on it."""
        m = body_masks.get(cams[ci].channel)
        if m is None:
            return lidar_depth
        out = lidar_depth.copy()
        out[m] = 0.0
        return out

    t0_us = BASE_TIMESTAMP_US + s * 1_000_000_000 + int(rng.integers(0, 1000)) * 1000
    key_us = [t0_us + k * KEYFRAME_INTERVAL_US + int(rng.integers(-800, 800)) for k in range(samples)]
    cam_us = [[t - c.offset_us + int(rng.integers(-200, 200)) for c in cams] for t in key_us]

    def tsec(t_us: int) -> float:
        return (t_us - t0_us) * 1e-6

    def T_road_ego(t_us: int) -> np.ndarray:
        return sc.ego_pose_road(world, tsec(t_us))

    # LiDAR timeline: (timestamp, keyframe index or -1, keyframe that follows).
    lidar_times: list[tuple[int, int, int]] = []
    for k in range(samples):
        if k > 0:
            step = (key_us[k] - key_us[k - 1]) // (sweeps_between + 1)
            lidar_times += [(key_us[k - 1] + j * step, -1, k) for j in range(1, sweeps_between + 1)]
        lidar_times.append((key_us[k], k, k))

    def failure_side(pattern: str, k: int, ci: int, r, lidar_depth: np.ndarray, mask=None) -> tuple:
        """(rgb, record fields, truth arrays) of a (b)-(d) injection on camera ``ci`` of keyframe ``k``,
        rendered as ``r``: the image side ((b) exposure, (d) blur) and the model side (the depth the sim
        model perceives on the region it gets wrong; ``mask`` is the billboard of (c)). Seeded per slot,
        so judging a slot (relocation rule) and writing it give the same result."""
        rgb, rec = r.rgb, {}
        r_inj = _seq(seed, s, 4, k, ci)
        if pattern == "b":
            rgb, params = inj.apply_exposure(rgb, r_inj)
            rec.update(params)
        elif pattern == "d":
            rgb, params = inj.apply_motion_blur(rgb, r_inj)
            rec.update(params)
        region, seen, invalid, err = inj.wrong_depth(
            pattern,
            r.depth,
            lidar_depth,
            rgb,
            _seq(seed, s, 6, k, ci),
            region=mask,
            blur=rec if pattern == "d" else None,
        )
        arrays = {"inject_mask": region, "inject_depth": seen}
        if invalid.any():
            arrays["inject_invalid"] = invalid
        rec["model_error"] = err
        if pattern != "c":
            rec["lidar_pixel_share"] = err["region_lidar_share"]
        return rgb, rec, arrays

    # Where each injection finally lands, (frame, channel) -> pattern, and what the relocation rule
    # (labelgen.synthetic.inject) recorded for (b)-(d).
    taken: dict[inj.Slot, str] = {(s, p.frame, p.channel): p.pattern for p in plan}
    relocation: dict[tuple[int, str], dict] = {}

    def settle(p: inj.PlannedInjection, slot: inj.Slot | None, tries: list[dict]) -> tuple[int, str]:
        """Record where a (b)-(d) injection went (``slot`` None: nowhere qualified, it stays)."""
        planned = (s, p.frame, p.channel)
        final_slot = slot or planned
        del taken[planned]
        taken[final_slot] = p.pattern
        judged = next((t for t in tries if (t["frame_index"], t["camera"]) == final_slot[1:]), {})
        rec = {"expressible": slot is not None, "lidar_depth_ratio": judged.get("lidar_depth_ratio")}
        if final_slot != planned:
            rec["moved_from"] = {"frame_index": p.frame, "camera": p.channel}
        if final_slot != planned or slot is None:
            rec["relocation_tries"] = tries
        relocation[final_slot[1:]] = rec
        return final_slot[1:]

    # World-changing injections first: occluders must exist before anything is cast.
    occluder: dict[tuple[int, str], tuple[int, dict]] = {}

    def place(pattern: str, k: int, ci: int) -> tuple[int, dict, np.ndarray | None]:
        """Place the verified trailer / billboard before camera ``ci`` of keyframe ``k``; also returns the
        camera's LiDAR depth image of the accepted placement cast (None if none was cast for it)."""
        T_rc = T_road_ego(cam_us[k][ci]) @ cams[ci].T_ego_cam
        half_fov = float(np.arctan(width / 2 / cams[ci].K[0, 0]))
        # The keyframe sweep is what labelgen projects into this camera (no sweep aggregation
        # by default), so the placement is checked against it.
        t_key = key_us[k]
        T_rl_key = T_road_ego(t_key) @ lidar.T_ego_lidar
        views: dict[int, np.ndarray] = {}

        def share(obj: int) -> float:
            sh, views[obj] = inj.lidar_object_view(
                world, lidar, T_rl_key, tsec(t_key), cams[ci], T_rc, obj, body_masks.get(cams[ci].channel)
            )
            return sh

        obj, params = inj.place_verified_occluder(world, pattern, T_rc, tsec(cam_us[k][ci]), half_fov, share)
        return obj, params, views.get(obj)

    for p in plan:
        if p.pattern == "a":
            obj, params, _ = place("a", p.frame, CAMERA_CHANNELS.index(p.channel))
            occluder[(p.frame, p.channel)] = (obj, params)
        elif p.pattern == "c":

            def judge_c(slot: inj.Slot) -> tuple[bool, dict]:
                _s, k, ch = slot
                ci = CAMERA_CHANNELS.index(ch)
                obj, params, view = place("c", k, ci)
                shr = float(params["lidar_share_at_placement"])
                ratio = inj.lidar_depth_ratio(view) if view is not None else None
                ok = shr >= inj.MIN_LIDAR_SHARE["c"] and ratio is not None and ratio >= inj.MIN_DEPTH_RATIO
                info = {"lidar_share": shr, "lidar_depth_ratio": ratio}
                if ok:
                    # A balanced error must exist. Judged on the placement cast (the sweeps are not cast yet);
                    # the written image's model error is recomputed on the written keyframe sweep.
                    t_us = cam_us[k][ci]
                    T_rc = T_road_ego(t_us) @ cams[ci].T_ego_cam
                    r = render_camera(world, cams[ci], T_rc, tsec(t_us), _seq(seed, s, 3, k, ci), body_on(ci))
                    ok = info["balanced"] = bool(
                        failure_side("c", k, ci, r, view, r.object_id == obj)[1]["model_error"]["balanced"]
                    )
                if ok:
                    occluder[(k, ch)] = (obj, params)
                else:
                    sc.remove_object(world, obj)
                return ok, info

            slots = inj.relocation_slots(seed, s, p.frame, p.channel, samples)
            slot, tries = inj.relocate((s, p.frame, p.channel), "c", taken, slots, judge_c)
            if slot is None:  # nowhere better: the planned camera keeps its best placement
                obj, params, _ = place("c", p.frame, CAMERA_CHANNELS.index(p.channel))
                occluder[(p.frame, p.channel)] = (obj, params)
            settle(p, slot, tries)

    sweeps = []
    for i, (t_us, _k, _nk) in enumerate(lidar_times):
        T_rl = T_road_ego(t_us) @ lidar.T_ego_lidar
        sweeps.append(cast_sweep(world, lidar, T_rl, tsec(t_us), _seq(seed, s, 2, i)))

    date = time.strftime("%Y-%m-%d-%H-%M-%S", time.gmtime(t0_us // 1_000_000))
    logfile = f"synth-{date}+0000"
    log_tok = writer.log(name, logfile, date[:10])
    sample_tokens = [token(seed, "sample", name, k) for k in range(samples)]
    cs_lidar = writer.calibrated_sensor(
        f"{name}/{LIDAR_CHANNEL}", writer.sensor_tokens[LIDAR_CHANNEL], lidar.T_ego_lidar, None
    )
    cs_cams = [
        writer.calibrated_sensor(f"{name}/{c.channel}", writer.sensor_tokens[c.channel], c.T_ego_cam, c.K) for c in cams
    ]

    def image_rel(k: int, ci: int) -> str:
        ch = CAMERA_CHANNELS[ci]
        return f"samples/{ch}/{logfile}__{ch}__{cam_us[k][ci]}.jpg"

    def lidar_rel(i: int) -> str:
        t_us, k, _ = lidar_times[i]
        folder = "samples" if k >= 0 else "sweeps"
        return f"{folder}/{LIDAR_CHANNEL}/{logfile}__{LIDAR_CHANNEL}__{t_us}.pcd.bin"

    key_sweep = {k: i for i, (_t, k, _n) in enumerate(lidar_times) if k >= 0}

    # Pattern (e): remove the LiDAR points seen by that camera outside a small patch, from the
    # keyframe sweep and the sweeps since the previous keyframe (what sweep aggregation would add).
    e_records: dict[tuple[int, str], dict] = {}
    for p in plan:
        if p.pattern != "e":
            continue
        ci = CAMERA_CHANNELS.index(p.channel)
        cam = cams[ci]
        T_rc = T_road_ego(cam_us[p.frame][ci]) @ cam.T_ego_cam
        r_inj = _seq(seed, s, 5, p.frame, ci)
        size = 0.08 * width
        cu, cv_ = r_inj.uniform(0.3, 0.7) * width, r_inj.uniform(0.62, 0.85) * height
        patch = (cu - size / 2, cv_ - size / 2, cu + size / 2, cv_ + size / 2)
        removed_total, neighbour_removed, modified = 0, dict.fromkeys(CAMERA_CHANNELS, 0), []
        first = key_sweep[p.frame - 1] + 1 if p.frame > 0 else key_sweep[p.frame]
        for i in range(first, key_sweep[p.frame] + 1):
            T_rl = T_road_ego(lidar_times[i][0]) @ lidar.T_ego_lidar
            pts_road = transform_points(T_rl, sweeps[i][:, :3])
            u, v, _z, idx = project_points(transform_points(inv_T(T_rc), pts_road), cam.K, width, height, None, 0.1)
            drop = idx[~inj.keep_patch_mask(u, v, patch)]
            if i == key_sweep[p.frame]:
                for cj, other in enumerate(cams):
                    if cj == ci:
                        continue
                    T_ro = T_road_ego(cam_us[p.frame][cj]) @ other.T_ego_cam
                    _u, _v, _z2, idx_o = project_points(
                        transform_points(inv_T(T_ro), pts_road[drop]), other.K, width, height
                    )
                    neighbour_removed[other.channel] = int(len(idx_o))
            removed_total += len(drop)
            sweeps[i] = np.delete(sweeps[i], drop, axis=0)
            modified.append(lidar_rel(i))
        e_records[(p.frame, p.channel)] = {
            "patch_px": [float(v) for v in patch],
            "points_removed": int(removed_total),
            "other_camera_points_removed": {k: v for k, v in neighbour_removed.items() if k != p.channel},
            "lidar_files_modified": modified,
        }

    # (b) and (d) change only the image and the model: the relocation rule is judged on the final
    # LiDAR (after (e) removed its points), as labelgen will project it.
    key_pts: dict[int, np.ndarray] = {}

    def key_points(k: int) -> np.ndarray:
        if k not in key_pts:
            T_rl = T_road_ego(key_us[k]) @ lidar.T_ego_lidar
            key_pts[k] = transform_points(T_rl, sweeps[key_sweep[k]][:, :3])
        return key_pts[k]

    # The world is final from here on: renders are cached and reused when the images are written.
    renders: dict[tuple[int, int], object] = {}
    counted: set[tuple[int, int]] = set()

    def rendered(k: int, ci: int):
        if (k, ci) not in renders:
            t_us = cam_us[k][ci]
            T_rc = T_road_ego(t_us) @ cams[ci].T_ego_cam
            renders[(k, ci)] = render_camera(world, cams[ci], T_rc, tsec(t_us), _seq(seed, s, 3, k, ci), body_on(ci))
            if image_rendered is not None and (k, ci) not in counted:
                counted.add((k, ci))
                image_rendered()
        return renders[(k, ci)]

    judged_side: dict[tuple[int, str, str], tuple] = {}

    def judge_bd(slot: inj.Slot, pattern: str) -> tuple[bool, dict]:
        _s, k, ch = slot
        ci = CAMERA_CHANNELS.index(ch)
        T_rc = T_road_ego(cam_us[k][ci]) @ cams[ci].T_ego_cam
        lidar_depth = visible(ci, _sparse_depth(key_points(k), T_rc, cams[ci]))
        ratio = inj.lidar_depth_ratio(lidar_depth)
        if ratio < inj.MIN_DEPTH_RATIO:
            return False, {"lidar_depth_ratio": ratio}
        side = judged_side[(k, ch, pattern)] = failure_side(pattern, k, ci, rendered(k, ci), lidar_depth)
        balanced = bool(side[1]["model_error"]["balanced"])
        return balanced, {"lidar_depth_ratio": ratio, "balanced": balanced}

    for p in plan:
        if p.pattern in ("b", "d"):
            slots = inj.relocation_slots(seed, s, p.frame, p.channel, samples)
            judge = lambda slot, pat=p.pattern: judge_bd(slot, pat)  # noqa: E731
            settle(p, *inj.relocate((s, p.frame, p.channel), p.pattern, taken, slots, judge))
    by_image = {(k, ch): pat for (_s, k, ch), pat in taken.items()}
    # Far-depth model outliers go to images the (a)-(e) schedule left clean.
    for slot in inj.collapse_slots(seed, s, samples, n_collapse, set(by_image)):
        by_image[slot] = inj.COLLAPSE_PATTERN

    # LiDAR blobs and sample_data.
    lidar_records = []
    for i, (t_us, k, nk) in enumerate(lidar_times):
        rel = lidar_rel(i)
        writer.blob(rel, points_to_bin(sweeps[i]))
        lidar_records.append(
            {
                "token": token(seed, "sample_data", name, LIDAR_CHANNEL, t_us),
                "sample_token": sample_tokens[nk],
                "ego_pose_token": writer.ego_pose(
                    f"{name}/{LIDAR_CHANNEL}/{t_us}", world.T_world_road @ T_road_ego(t_us), t_us
                ),
                "calibrated_sensor_token": cs_lidar,
                "timestamp": int(t_us),
                "fileformat": "pcd",
                "is_key_frame": k >= 0,
                "height": 0,
                "width": 0,
                "filename": rel,
            }
        )
    writer.sample_data_chain(lidar_records)

    # Cameras: render, inject image-side failures, write JPEG + truth.
    truth_dir = writer.root / "truth"
    frames_json = []
    cam_records: list[list[dict]] = [[] for _ in cams]
    for k in range(samples):
        i_key = key_sweep[k]
        key_pts_road = key_points(k)
        cams_json = {}
        for ci, cam in enumerate(cams):
            t_us = cam_us[k][ci]
            T_rc = T_road_ego(t_us) @ cam.T_ego_cam
            r = rendered(k, ci)
            del renders[(k, ci)]  # each camera is written once; keep the cache small
            rgb = r.rgb
            rel = image_rel(k, ci)
            arrays = {"depth": r.depth}
            pattern = by_image.get((k, cam.channel))
            body_px = body_masks.get(cam.channel)
            if pattern is None and body_px is not None:
                pattern = "ego_body"
            if pattern is not None:
                rec = {"image_path": rel, "pattern": pattern, "scene": name, "frame_index": k, "camera": cam.channel}
                rec.update(relocation.get((k, cam.channel), {}))
                seen_lidar = _sparse_depth(key_pts_road, T_rc, cam)
                lidar_depth = visible(ci, seen_lidar)
                lidar_px = lidar_depth > 0
                if pattern in ("a", "c"):
                    obj, params = occluder[(k, cam.channel)]
                    mask = r.object_id == obj
                    arrays["inject_mask"] = mask
                    rec.update(params)
                    rec["image_share"] = float(mask.mean())
                    rec["lidar_pixel_share"] = float((lidar_px & mask).sum() / max(1, lidar_px.sum()))
                if pattern in ("b", "c", "d"):
                    side = judged_side.get((k, cam.channel, pattern))
                    if side is None:
                        side = failure_side(pattern, k, ci, r, lidar_depth, arrays.get("inject_mask"))
                    rgb, fields, truth_arrays = side
                    rec.update(fields)
                    arrays.update(truth_arrays)
                elif pattern == "e":
                    rec.update(e_records[(k, cam.channel)])
                    rec["lidar_points_in_image"] = int(lidar_px.sum())
                elif pattern == inj.COLLAPSE_PATTERN:
                    region, seen, err = inj.far_depth_outliers(r.depth, lidar_depth, _seq(seed, s, 8, k, ci), body_px)
                    arrays.update(inject_mask=region, inject_depth=seen)
                    rec["model_error"] = err
                    rec["lidar_pixel_share"] = err["region_lidar_share"]
                if body_px is not None:
                    on_body = int(((seen_lidar > 0) & body_px).sum())
                    rec["ego_body"] = {
                        "mask_path": body_mask_path(name, cam.channel),
                        "image_share": float(body_px.mean()),
                        "lidar_pixels_on_body": on_body,
                        "lidar_pixel_share": on_body / max(1, int((seen_lidar > 0).sum())),
                    }
                injections.append(rec)
            writer.blob(rel, encode_jpeg(rgb, jpeg_quality))
            write_npz(truth_dir / f"{Path(rel).name[: -len('.jpg')]}.npz", **arrays)
            T_we = world.T_world_road @ T_road_ego(t_us)
            cam_records[ci].append(
                {
                    "token": token(seed, "sample_data", name, cam.channel, t_us),
                    "sample_token": sample_tokens[k],
                    "ego_pose_token": writer.ego_pose(f"{name}/{cam.channel}/{t_us}", T_we, t_us),
                    "calibrated_sensor_token": cs_cams[ci],
                    "timestamp": int(t_us),
                    "fileformat": "jpg",
                    "is_key_frame": True,
                    "height": height,
                    "width": width,
                    "filename": rel,
                }
            )
            cams_json[cam.channel] = {
                "timestamp_us": int(t_us),
                "T_world_ego": [float(v) for v in T_we.ravel()],
                "image_path": rel,
            }
        frames_json.append(
            {
                "index": k,
                "timestamp_us": int(key_us[k]),
                "T_world_ego": [float(v) for v in (world.T_world_road @ T_road_ego(key_us[k])).ravel()],
                "lidar_path": lidar_rel(i_key),
                "cameras": cams_json,
            }
        )
    for recs in cam_records:
        writer.sample_data_chain(recs)
    body_json = None
    if body is not None:
        body_json = body.to_json()
        body_json["cameras"] = {}
        for ch, m in body_masks.items():
            rel_mask = body_mask_path(name, ch)
            writer.blob(rel_mask, encode_mask_png(m))
            body_json["cameras"][ch] = {"mask_path": rel_mask, "image_share": float(m.mean())}
    scene_tok = writer.scene(name, log_tok, sample_tokens, f"labelgen synthetic street, seed {seed}, scene {s}")
    writer.samples(scene_tok, sample_tokens, key_us)
    return {
        "name": name,
        "token": scene_tok,
        "log_token": log_tok,
        "logfile": logfile,
        "scene_seed": scene_seed,
        "speed_mps": world.speed_mps,
        "T_world_road": [float(v) for v in world.T_world_road.ravel()],
        "primitives": int(world.prims.count),
        "lidar_sweeps": len(lidar_times),
        "ego_body": body_json,
        "frames": frames_json,
    }
