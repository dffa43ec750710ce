"""A dataset store in numbers: what ``geoalign info`` prints."""

from __future__ import annotations

from typing import Any

import numpy as np

from geoalign.io.store import DatasetStore


def dataset_summary(store: DatasetStore) -> dict[str, Any]:
    meta = store.meta
    dsm = store.read_dsm()
    region = np.asarray(meta.split.eval_region, dtype=float)
    runs = [
        {"name": r.name, "spins": r.spins, "length_km": r.length_m / 1000.0, "duration_s": r.t_end - r.t_start}
        for r in meta.runs
    ]
    eval_share = _eval_share(store)
    return {
        "name": meta.name,
        "crs": meta.crs,
        "origin": list(meta.origin),
        "runs": runs,
        "total_km": sum(r["length_km"] for r in runs),
        "total_spins": sum(r["spins"] for r in runs),
        "extent_map": list(dsm.bounds()),
        "dsm_resolution_m": dsm.resolution,
        "eval_region_local": region.tolist(),
        "eval_share_of_poses": eval_share,
        "has_truth": (store.root / "truth").is_dir(),
    }


def _eval_share(store: DatasetStore) -> float:
    """Share of GNSS fixes inside the held-out region (a proxy for the share of driving)."""
    xy = np.vstack([store.read_gnss(r).xyz_local[:, :2] for r in store.run_names])
    return float(store.in_eval_region(xy).mean()) if len(xy) else 0.0


def summary_table(s: dict[str, Any]):
    from rich.table import Table

    t = Table(title=f"dataset {s['name']}", show_header=False, title_justify="left")
    t.add_column("what", style="bold")
    t.add_column("value")
    e = s["extent_map"]
    t.add_row("CRS", f"{s['crs']}  origin E {s['origin'][0]:.1f} N {s['origin'][1]:.1f} H {s['origin'][2]:.1f}")
    t.add_row(
        "extent",
        f"E {e[0]:.1f}..{e[2]:.1f}  N {e[1]:.1f}..{e[3]:.1f}  ({(e[2] - e[0]):.0f} x {(e[3] - e[1]):.0f} m, DSM {s['dsm_resolution_m']} m)",
    )
    t.add_row(
        "runs",
        f"{len(s['runs'])}: " + ", ".join(f"{r['name']} {r['length_km']:.2f} km/{r['spins']} spins" for r in s["runs"]),
    )
    t.add_row("total", f"{s['total_km']:.2f} km, {s['total_spins']} spins")
    t.add_row("split", f"held-out rectangle, {100 * s['eval_share_of_poses']:.1f}% of GNSS fixes inside")
    t.add_row("truth", "yes (simulator)" if s["has_truth"] else "no")
    return t
