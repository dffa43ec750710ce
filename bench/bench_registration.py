"""Registration: small_gicp GICP vs VGICP (vs Open3D when importable) and DSM targets compared.

Run: ``python bench/bench_registration.py [STORE]``. Without STORE it simulates the tiny world
into a temporary folder first (about 15 s). Two parts, one run:

1. the real scan pair (shared/data/real): GICP vs VGICP (and Open3D's GICP as a peer when
   importable) — median time and error against the reference transform;
2. 1 s submaps of the simulated drives (true poses) against the misregistered DSM, recovering the
   known misregistration E(x) from an identity start: DSM-with-walls target (GICP and VGICP) vs
   the raw airborne points (GICP) — accepted, non-degenerate, RMS error at the submap centre,
   and the NEES of the reported covariances. Ratios matter, not absolute times.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geoalign.io.pointcloud import read_ply_xyz
from geoalign.io.store import DatasetStore
from geoalign.registration import (
    RegistrationConfig,
    calibrate_covariance_scale,
    covariance_from_hessian,
    nees,
    prepare,
    register,
    tangent_error,
)
from geoalign.registration.dsm_target import build_dsm_target
from geoalign.registration.submaps import submap_at_time

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
SUBMAP_S = 1.0
SUBMAP_EVERY = 90  # pose samples between submaps (9 s of driving): ~14 submaps


def _err(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    dR = T_ref[:3, :3].T @ T[:3, :3]
    return float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3])), float(np.degrees(Rotation.from_matrix(dR).magnitude()))


def _median_time(fn, reps: int = 5) -> tuple[float, object]:
    times, out = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def bench_real_pair() -> list[dict]:
    """GICP vs VGICP (and Open3D) on the real scans from a 1 m / 3 deg perturbed start."""
    src = read_ply_xyz(REAL / "small_gicp_source.ply").astype(np.float64)
    tgt = read_ply_xyz(REAL / "small_gicp_target.ply").astype(np.float64)
    T_ref = np.loadtxt(REAL / "small_gicp_T_target_source.txt")
    U, _, Vt = np.linalg.svd(T_ref[:3, :3])
    T_ref[:3, :3] = U @ Vt
    P = np.eye(4)
    P[:3, :3] = Rotation.from_euler("z", 3.0, degrees=True).as_matrix()
    P[:3, 3] = [1.0, 0.0, 0.0]
    rows = []
    for typ in ("GICP", "VGICP"):
        cfg = RegistrationConfig(
            source_voxel_m=0.25, target_voxel_m=0.25, max_correspondence_distance_m=1.0, registration_type=typ
        )

        def run(cfg: RegistrationConfig = cfg) -> object:  # preprocessing included, as a loop closure pays
            return register(prepare(src, cfg), prepare(tgt, cfg, "target"), T_ref @ P, cfg)

        dt, res = _median_time(run)
        rows.append(
            {
                "case": f"real pair small_gicp {typ}",
                "time_s": dt,
                "err_m": _err(res.T_target_source, T_ref)[0],
                "err_deg": _err(res.T_target_source, T_ref)[1],
                "accepted": int(res.accepted),
            }
        )
    rows.append(_open3d_peer(src, tgt, T_ref, P))
    return rows


def _open3d_peer(src: np.ndarray, tgt: np.ndarray, T_ref: np.ndarray, P: np.ndarray) -> dict:
    try:
        import open3d as o3d
    except ImportError:
        print("open3d is not importable: the Open3D GICP peer is skipped")
        return {"case": "real pair Open3D GICP", "skipped": "open3d not importable"}
    reg = o3d.pipelines.registration

    def run() -> np.ndarray:
        a, b = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
        a.points, b.points = o3d.utility.Vector3dVector(src), o3d.utility.Vector3dVector(tgt)
        a, b = a.voxel_down_sample(0.25), b.voxel_down_sample(0.25)
        return reg.registration_generalized_icp(a, b, 1.0, T_ref @ P).transformation

    dt, T = _median_time(run)
    e = _err(np.asarray(T), T_ref)
    return {"case": "real pair Open3D GICP", "time_s": dt, "err_m": e[0], "err_deg": e[1], "accepted": 1}


def _submaps(store: DatasetStore) -> list[tuple[np.ndarray, np.ndarray]]:
    """(points, E) per submap: 1 s of spins at true poses, and the DSM's local misregistration."""
    from geoalign.sim.truth import SimTruth

    truth = SimTruth.of(store)
    out = []
    for run in store.run_names:
        t, T = truth.world_poses(run)
        E = truth.field_dsm.transform_poses(T) @ np.linalg.inv(T)
        reader = store.spins(run)
        for i in range(20, len(t) - 20, SUBMAP_EVERY):
            pts = submap_at_time(reader, t, T, store.meta.T_vehicle_lidar, t[i], t[i] + SUBMAP_S, voxel=0.25)
            out.append((pts, E[min(i + 5, len(t) - 1)]))
    return out


def bench_dsm_targets(store: DatasetStore) -> list[dict]:
    cfg = RegistrationConfig()
    t0 = time.perf_counter()
    targets = {"DSM+walls": build_dsm_target(store.read_dsm(), store.origin, None, cfg, with_walls=True)}
    t_walls = time.perf_counter() - t0
    targets["raw airborne points"] = prepare(store.read_dsm_points_local(), cfg, role="target")
    print(
        f"targets built once: DSM+walls {len(targets['DSM+walls'])} pts in {t_walls:.1f} s, "
        f"raw {len(targets['raw airborne points'])} pts"
    )
    subs = [(prepare(p, cfg), E) for p, E in _submaps(store)]
    cases = [("DSM+walls", "GICP"), ("DSM+walls", "VGICP"), ("raw airborne points", "GICP")]
    rows = [_run_case(subs, targets[name], replace(cfg, registration_type=typ), f"{name} {typ}") for name, typ in cases]
    return rows + [_open3d_submap_case(subs, targets["DSM+walls"], cfg)]


def _open3d_submap_case(subs, target, cfg: RegistrationConfig) -> dict:
    """Open3D's GICP on the same prepared submaps and DSM+walls points, same correspondence
    distance and iteration cap; the target's covariances estimated once, as small_gicp's are."""
    try:
        import open3d as o3d
    except ImportError:
        return {"case": "submap vs DSM+walls Open3D GICP", "skipped": "open3d not importable"}
    reg = o3d.pipelines.registration
    knn = o3d.geometry.KDTreeSearchParamKNN(cfg.num_neighbors)
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target.points))
    tgt.estimate_covariances(knn)
    criteria = reg.ICPConvergenceCriteria(max_iteration=cfg.max_iterations)
    times, ec, yaw = [], [], []
    for S, E in subs:
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(S.points))
        src.estimate_covariances(knn)  # outside the timing, as small_gicp's prepare() is in _run_case
        t0 = time.perf_counter()
        T = np.asarray(
            reg.registration_generalized_icp(
                src,
                tgt,
                cfg.max_correspondence_distance_m,
                np.eye(4),
                reg.TransformationEstimationForGeneralizedICP(),
                criteria,
            ).transformation
        )
        times.append(time.perf_counter() - t0)
        C = np.eye(4)
        C[:3, 3] = S.points.mean(axis=0)
        e = tangent_error(T @ C, E @ C)
        ec.append(np.linalg.norm(e[3:]))
        yaw.append(np.degrees(e[2]))
    return {
        "case": "submap vs DSM+walls Open3D GICP",
        "n": len(subs),
        "time_s": float(np.median(times)),
        "rms_all_m": float(np.sqrt(np.mean(np.square(ec)))),
        "p50_m": float(np.median(ec)),
        "rms_yaw_deg": float(np.sqrt(np.mean(np.square(yaw)))),
    }


def _run_case(subs, target, cfg: RegistrationConfig, label: str) -> dict:
    times, ec, yaw, errs, covs, raw_covs, usable, every = [], [], [], [], [], [], [], []
    unit = replace(cfg, covariance_scale=1.0, sigma_floor_rot_rad=0.0, sigma_floor_trans_m=0.0)
    for S, E in subs:
        t0 = time.perf_counter()
        r = register(S, target, np.eye(4), cfg)
        times.append(time.perf_counter() - t0)
        C = np.eye(4)
        C[:3, 3] = r.center
        e = tangent_error(r.T_target_source @ C, E @ C)  # error about the submap centre
        ok = r.accepted and not r.degenerate
        usable.append(ok)
        every.append(np.linalg.norm(e[3:]))
        if r.accepted:
            ec.append(np.linalg.norm(e[3:]))
            yaw.append(np.degrees(e[2]))
        if ok:
            errs.append(e)
            covs.append(r.covariance_at_center)
            raw_covs.append(covariance_from_hessian(r.hessian, r.center, r.radius_m, unit)[0])
    n = len(subs)
    row = {
        "case": f"submap vs {label}",
        "n": n,
        "time_s": float(np.median(times)),
        "accepted": len(ec),
        "usable": int(sum(usable)),
        "rms_m": float(np.sqrt(np.mean(np.square(ec)))) if ec else float("nan"),
        "rms_all_m": float(np.sqrt(np.mean(np.square(every)))),  # accepted or not: to compare with Open3D
        "p50_m": float(np.median(ec)) if ec else float("nan"),
        "rms_yaw_deg": float(np.sqrt(np.mean(np.square(yaw)))) if yaw else float("nan"),
    }
    if len(errs) >= 3:
        row["mean_nees"] = float(np.mean(nees(np.array(errs), np.array(covs))))
        row["s_calibrated"] = calibrate_covariance_scale(np.array(errs), np.array(raw_covs))
    return row


def _print_table(rows: list[dict]) -> None:
    cols = [
        "case",
        "n",
        "time_s",
        "accepted",
        "usable",
        "err_m",
        "err_deg",
        "rms_m",
        "rms_all_m",
        "p50_m",
        "rms_yaw_deg",
        "mean_nees",
        "s_calibrated",
    ]
    print(" | ".join(cols))
    for r in rows:
        cells = [f"{r[c]:.4g}" if isinstance(r.get(c), float) else str(r.get(c, "")) for c in cols]
        print(" | ".join(cells))


def main(argv: list[str]) -> None:
    t0 = time.perf_counter()
    rows = bench_real_pair()
    with tempfile.TemporaryDirectory() as tmp:
        if argv:
            store = DatasetStore.open(argv[0])
        else:
            from geoalign.config import load_sim_preset
            from geoalign.sim.world import simulate

            simulate(load_sim_preset("tiny"), Path(tmp) / "world")
            store = DatasetStore.open(Path(tmp) / "world")
        rows += bench_dsm_targets(store)
    by = {r["case"]: r for r in rows}
    g, v = by["real pair small_gicp GICP"], by["real pair small_gicp VGICP"]
    w, wv, raw = (by[f"submap vs {k}"] for k in ("DSM+walls GICP", "DSM+walls VGICP", "raw airborne points GICP"))
    ratios = {
        "real VGICP/GICP time": v["time_s"] / g["time_s"],
        "submap VGICP/GICP time": wv["time_s"] / w["time_s"],
        "submap VGICP/GICP rms": wv["rms_m"] / w["rms_m"],
        "submap raw/walls rms": raw["rms_m"] / w["rms_m"],
        "submap raw/walls usable": raw["usable"] / max(w["usable"], 1),
    }
    if "time_s" in by["real pair Open3D GICP"]:
        ratios["real Open3D/small_gicp time"] = by["real pair Open3D GICP"]["time_s"] / g["time_s"]
        ratios["real Open3D/small_gicp error"] = by["real pair Open3D GICP"]["err_m"] / max(g["err_m"], 1e-9)
    o3d_sub = by["submap vs DSM+walls Open3D GICP"]
    if "time_s" in o3d_sub:
        ratios["submap Open3D/small_gicp time"] = o3d_sub["time_s"] / w["time_s"]
        ratios["submap Open3D/small_gicp rms (all submaps)"] = o3d_sub["rms_all_m"] / w["rms_all_m"]
    _print_table(rows)
    for k, val in ratios.items():
        print(f"{k}: {val:.3g}")
    print(json.dumps({"rows": rows, "ratios": ratios, "total_s": time.perf_counter() - t0}))


if __name__ == "__main__":
    main(sys.argv[1:])
