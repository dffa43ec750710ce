"""A dataset store in numbers: what ``geoalign info`` prints. Every part is optional in a real
store (no aerial data yet, no runs yet, no split), and the summary says what is missing instead
of failing on it."""

from __future__ import annotations

from typing import Any

import numpy as np

from geoalign.io.lock import leftovers
from geoalign.io.raster import Raster
from geoalign.io.store import DatasetStore


def dataset_summary(store: DatasetStore) -> dict[str, Any]:
    meta = store.meta
    runs = [
        {"name": r.name, "spins": r.spins, "length_km": r.length_m / 1000.0, "duration_s": r.t_end - r.t_start}
        for r in meta.runs
    ]
    xy = gnss_xy(store)
    dsm = store.read_dsm() if store.has_aerial else None
    return {
        "name": meta.name,
        "crs": meta.crs,
        "origin": list(meta.origin),
        "runs": runs,
        "total_km": sum(r["length_km"] for r in runs),
        "total_spins": sum(r["spins"] for r in runs),
        "aerial": list(meta.aerial),
        "extent_map": list(dsm.bounds()) if dsm is not None else None,
        "dsm_resolution_m": dsm.resolution if dsm is not None else None,
        "dsm_covers_gnss": dsm_coverage(dsm, store.to_map(xy)) if dsm is not None and len(xy) else None,
        "eval_region_local": np.asarray(meta.split.eval_region).tolist() if meta.split else None,
        "eval_share_of_poses": float(store.in_eval_region(xy).mean()) if meta.split and len(xy) else None,
        "has_truth": store.has_truth,
        "leftovers": [str(p.relative_to(store.root)) for p in leftovers(store.root)],
    }


def gnss_xy(store: DatasetStore) -> np.ndarray:
    """Every run's GNSS fixes (N,2), local frame."""
    parts = [store.read_gnss(r).xyz_local[:, :2] for r in store.run_names]
    return np.vstack(parts) if parts else np.zeros((0, 2))


def dsm_coverage(dsm: Raster, xy_map: np.ndarray) -> float:
    """Share of the fixes (map frame) over a valid DSM height: below 1, the drives leave the map."""
    heights = dsm.sample(xy_map[:, 0], xy_map[:, 1])
    return float(np.isfinite(heights).mean())


def summary_table(s: dict[str, Any]):
    from rich.table import Table

    t = Table(title=f"dataset {s['name']}", show_header=False, title_justify="left")
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row("CRS", f"{s['crs']}  origin E {s['origin'][0]:.1f} N {s['origin'][1]:.1f} H {s['origin'][2]:.1f}")
    t.add_row("aerial", _aerial_line(s))
    runs = ", ".join(f"{r['name']} {r['length_km']:.2f} km/{r['spins']} spins" for r in s["runs"])
    t.add_row("runs", f"{len(s['runs'])}: {runs}" if s["runs"] else "none yet: add one with `geoalign import drive`")
    t.add_row("total", f"{s['total_km']:.2f} km, {s['total_spins']} spins")
    share = s["eval_share_of_poses"]
    t.add_row(
        "split",
        "none (no held-out region)" if share is None else f"held-out region, {100 * share:.1f}% of GNSS fixes inside",
    )
    t.add_row("truth", "yes (simulator)" if s["has_truth"] else "no")
    if s["leftovers"]:
        t.add_row(
            "leftovers",
            f"[yellow]{len(s['leftovers'])} from interrupted writes[/] (the next writing command "
            f"removes them): {', '.join(s['leftovers'][:4])}" + (" ..." if len(s["leftovers"]) > 4 else ""),
        )
    return t


def _aerial_line(s: dict[str, Any]) -> str:
    if s["extent_map"] is None:
        return "none yet: add a DSM with `geoalign import aerial`"
    e = s["extent_map"]
    line = (
        f"{', '.join(s['aerial'])}; E {e[0]:.1f}..{e[2]:.1f}  N {e[1]:.1f}..{e[3]:.1f}  "
        f"({(e[2] - e[0]):.0f} x {(e[3] - e[1]):.0f} m, DSM {s['dsm_resolution_m'][0]:g} m)"
    )
    cover = s["dsm_covers_gnss"]
    if cover is not None and cover < 1.0:
        line += f"; [yellow]the DSM covers only {100 * cover:.1f}% of the GNSS fixes[/]"
    return line
