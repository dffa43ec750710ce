"""NEES calibration of the cross-modal path (geoalign register) on real data with known offsets.

Cases: the AHN4 tile's points (one random half, a 34 m crop) against a DSM made from the other
half and against those points; the real scan pair (a spinning-LiDAR scan against the other scan as
points and as a DSM of it, the reference transform as truth). Each is perturbed by random known
offsets (0.5-3 m, ±2.5°). The scale s of Σ = s·H⁻¹ that makes the (x, y, yaw) NEES match χ²₃
(median 2.366) is the robust median ratio; printed beside the NEES with the default s = 150.

    .venv/bin/python bench/experiments/cross_modal_nees.py [/path/to/shared/data/real]
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from geoalign.io.pointcloud import read_las_data, read_ply_xyz
from geoalign.registration.coarse import correction_matrix
from geoalign.registration.config import RegistrationConfig
from geoalign.registration.covariance import covariance_from_hessian
from geoalign.registration.cross_modal import (
    CrossModalConfig,
    rasterize_highest,
    solve,
    target_from_dsm,
    target_from_points,
    vertical_share,
)

CHI2_3_MEDIAN = 2.366
REAL = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[3] / "shared" / "data" / "real"
PER_CASE = 6


def cases(cfg: CrossModalConfig):
    """(name, source_local, target, origin, T_truth_offset) with the truth correction of the
    unperturbed source (identity for the tile, the reference for the pair)."""
    las = read_las_data(REAL / "aerial" / "ahn4_amsterdam" / "ahn_2496_9727.laz")
    xyz = np.column_stack([las.x, las.y, las.z]).astype(np.float64)
    cls = np.asarray(las.classification)
    half = np.random.default_rng(0).random(len(xyz)) < 0.5
    origin = np.floor(np.r_[xyz[:, :2].mean(axis=0), 0.0])
    loc = xyz - origin
    c = loc[:, :2].mean(axis=0)
    src = loc[~half & np.all(np.abs(loc[:, :2] - c) < 17.0, axis=1)]
    walls = vertical_share(src) >= cfg.min_vertical_share
    dsm = rasterize_highest(loc[half], origin, 0.5, "EPSG:28992")
    yield "AHN4 tile vs its DSM", src, target_from_dsm(dsm, origin, (-40, -40, 40, 40), walls), origin, np.eye(4)
    pts = target_from_points(loc[half], origin, "EPSG:28992", cfg, cls[half], walls)
    yield "AHN4 tile vs its points", src, pts, origin, np.eye(4)
    S = read_ply_xyz(REAL / "small_gicp_source.ply")
    T = read_ply_xyz(REAL / "small_gicp_target.ply")
    ref = np.loadtxt(REAL / "small_gicp_T_target_source.txt")
    o = np.array([125000.0, 486000.0, 0.0])
    walls = vertical_share(S) >= cfg.min_vertical_share
    yield "scan pair vs points", S, target_from_points(T, o, "EPSG:28992", cfg, None, walls), o, ref
    d = rasterize_highest(T, o, 0.5, "EPSG:28992")
    yield "scan pair vs its DSM", S, target_from_dsm(d, o, (-60, -90, 60, 30), walls), o, ref


def main() -> None:
    cfg = CrossModalConfig()
    rng = np.random.default_rng(11)
    rows = []
    for name, src, target, origin, truth0 in cases(cfg):
        centre = np.r_[src[:, :2].mean(axis=0), src[:, 2].mean()]
        for _ in range(PER_CASE):
            a, r, yaw = rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 3.0), rng.uniform(-2.5, 2.5)
            P = correction_matrix(r * np.cos(a), r * np.sin(a), np.radians(yaw), centre)
            moved = src @ P[:3, :3].T + P[:3, 3]
            res = solve(moved, target, origin, (0.0, 0.0, 0.0), cfg, "EPSG:28992")
            truth = truth0 @ np.linalg.inv(P)
            c = res.centre
            e_xy = (res.T_correction[:2, :2] - truth[:2, :2]) @ c[:2] + res.T_correction[:2, 3] - truth[:2, 3]
            e_yaw = np.arctan2(res.T_correction[1, 0], res.T_correction[0, 0]) - np.arctan2(truth[1, 0], truth[0, 0])
            e = np.r_[e_xy, e_yaw]
            reg = res.registration
            raw = replace(RegistrationConfig(), covariance_scale=1.0, sigma_floor_rot_rad=0.0, sigma_floor_trans_m=0.0)
            cov1 = covariance_from_hessian(reg.hessian, reg.center, reg.radius_m, raw)[0][np.ix_([3, 4, 2], [3, 4, 2])]
            cov150 = covariance_from_hessian(reg.hessian, reg.center, reg.radius_m, RegistrationConfig())[0]
            cov150 = cov150[np.ix_([3, 4, 2], [3, 4, 2])]
            rows.append((name, res.accepted, e, cov1, cov150))
            print(
                f"{name:24s} off {r:.2f} m {yaw:+.2f}° -> err {np.hypot(*e_xy):.3f} m {np.degrees(e_yaw):+.3f}° "
                f"accepted {res.accepted} {res.reason}",
                flush=True,
            )
    ok = [r for r in rows if r[1]]
    nees1 = np.array([e @ np.linalg.solve(c, e) for _, _, e, c, _ in ok])
    nees150 = np.array([e @ np.linalg.solve(c, e) for _, _, e, _, c in ok])
    s = float(np.median(nees1) / CHI2_3_MEDIAN)
    floors = RegistrationConfig()
    after = []
    for _, _, e, c1, _ in ok:
        c = c1 * s
        c[0, 0] = max(c[0, 0], floors.sigma_floor_trans_m**2)
        c[1, 1] = max(c[1, 1], floors.sigma_floor_trans_m**2)
        c[2, 2] = max(c[2, 2], floors.sigma_floor_rot_rad**2)
        after.append(e @ np.linalg.solve(c, e))
    after_a = np.array(after)
    print(f"\naccepted {len(ok)}/{len(rows)}; χ²₃: mean 3, median 2.366")
    print(f"NEES with s = 150 (+ floors): mean {nees150.mean():.2f}, median {np.median(nees150):.2f}")
    print(f"calibrated s = {s:.1f}")
    print(f"NEES with s = {s:.1f} (+ floors): mean {after_a.mean():.2f}, median {np.median(after_a):.2f}")
    for name in dict.fromkeys(r[0] for r in ok):
        sel = np.array([r[0] == name for r in ok])
        err = np.array([np.hypot(*r[2][:2]) for r in ok])[sel]
        print(
            f"  {name:24s} err RMS {np.sqrt(np.mean(err**2)):.3f} m, NEES(s) mean {after_a[sel].mean():.2f}, "
            f"NEES(150) mean {nees150[sel].mean():.2f}"
        )


if __name__ == "__main__":
    main()
