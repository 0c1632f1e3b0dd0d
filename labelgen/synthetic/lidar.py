"""Spinning LiDAR simulation against the synthetic world.

Public: :func:`cast_sweep`, :func:`points_to_bin`, :data:`REFLECTIVITY`.

A sweep is cast from the sensor pose at the sweep timestamp, i.e. the point cloud is what a
perfectly motion-compensated sweep would be (third-party nuScenes converters describe its sweeps as
compensated to the sweep timestamp; the official sources do not say). Each beam keeps its nearest return within the range limits;
ranges get 1 cm Gaussian noise. Points are written in the LiDAR sensor frame as the nuScenes
``.pcd.bin`` record: float32 x, y, z, intensity (0..255), ring index.
"""

from __future__ import annotations

import numpy as np

from labelgen.synthetic import scene as sc
from labelgen.synthetic.rig import LidarSpec, lidar_ray_dirs

__all__ = ["cast_sweep", "points_to_bin", "REFLECTIVITY"]

# Diffuse reflectivity per material id (lane paint and glass retro-reflect / specular: high / low).
# The last entry (the ego body) is never hit: the body is not part of the world the LiDAR is cast against.
REFLECTIVITY = np.array([0.0, 0.12, 0.2, 0.3, 0.35, 0.4, 0.55, 0.05, 0.03, 0.6, 0.25, 0.3, 0.5, 0.45, 0.5])


def cast_sweep(
    world: sc.World, spec: LidarSpec, T_road_lidar: np.ndarray, time_s: float, rng: np.random.Generator
) -> np.ndarray:
    """One full sweep at ``time_s``: (N, 5) float32 points in the LiDAR frame (x, y, z, intensity, ring).

    The azimuth phase of the sweep is random (real sweeps do not start at the same angle), so
    consecutive sweeps sample different directions, as with a real free-running sensor.
    """
    dirs_l = lidar_ray_dirs(spec, float(rng.uniform(0, 2 * np.pi / spec.azimuth_steps)))
    dirs_r = dirs_l @ T_road_lidar[:3, :3].T
    hits = sc.cast_rays(
        world,
        T_road_lidar[:3, 3],
        dirs_r,
        time_s,
        max_t=spec.max_range_m,
        grid=(len(spec.elevations_deg), spec.azimuth_steps),
    )
    ring = np.repeat(np.arange(len(spec.elevations_deg)), spec.azimuth_steps)
    rng_noise = rng.normal(0.0, spec.range_noise_m, len(hits.t))
    ok = np.isfinite(hits.t) & (hits.t >= spec.min_range_m)
    r = hits.t[ok] + rng_noise[ok]
    xyz = dirs_l[ok] * r[:, None]
    # Lambertian return: reflectivity x |cos(incidence)|, plus lane paint (bright road texture).
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal[ok], dirs_r[ok]))
    refl = REFLECTIVITY[hits.material[ok]]
    paint = (hits.material[ok] == sc.MAT_ROAD) & (
        (np.abs(np.abs(hits.local[ok, 1]) - 3.5) < 0.075) & (np.mod(hits.local[ok, 0], 9.0) < 3.0)
        | (np.abs(np.abs(hits.local[ok, 1]) - 6.75) < 0.08)
    )
    refl = np.where(paint, 0.9, refl)
    intensity = np.clip(np.rint(255.0 * refl * (0.3 + 0.7 * cos_inc) + rng.normal(0, 2.0, len(r))), 0, 255)
    return np.column_stack([xyz, intensity, ring[ok]]).astype(np.float32)


def points_to_bin(points: np.ndarray) -> bytes:
    """The nuScenes ``.pcd.bin`` bytes of (N, 5) points: little-endian float32, row-major."""
    return np.ascontiguousarray(points, dtype="<f4").tobytes()
