"""``import_aerial``: a DSM (from LAS/LAZ point tiles or GeoTIFFs) and optional orthophotos into a
dataset store, in the store's CRS and metres.

A new store is created when ``root`` holds none: its CRS is ``crs`` (required then), its origin
the centre of the DSM's extent rounded to 100 m with the median DSM height rounded to 1 m; it has
no runs and no LiDAR yet. An existing store keeps its CRS (``crs`` may repeat it), origin and runs;
its aerial products are only replaced with ``force``.

Everything is computed in memory first; the products are then written into a temporary folder
inside the store, swapped in for ``aerial/`` by renames, and ``dataset.yaml`` is replaced last.
An error at any point leaves the store as it was.

Output grids: the DSM is float32, north-up, at ``resolution`` on multiples of it, NaN where there
is no data; from points it holds the highest kept return per cell. With ``fill_gaps`` an empty
cell with at least 5 of its 8 neighbours valid takes the lowest of them, for 3 passes: holes up to
about 6 cells close, large voids stay NaN (see ``aerial_rasters.fill_small_gaps``). The orthophoto
is 3-band uint8 (0 = no data) at its own native ground sample distance, so no detail is lost, over
its footprint cut to the DSM's extent.
"""

from __future__ import annotations

import dataclasses
import glob
import os
import secrets
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyproj

from geoalign.errors import GeoalignError
from geoalign.ingest.aerial_points import LAS_SUFFIXES, crop_points, rasterize_highest, read_tiles
from geoalign.ingest.aerial_rasters import (
    RASTER_SUFFIXES,
    Grid,
    fill_small_gaps,
    footprint,
    read_dsm_tif,
    read_rgb,
    warp_dsm,
    warp_rgb,
)
from geoalign.ingest.crs import check_store_crs, same_crs
from geoalign.io.aerial_checks import laz_problems, raster_problems
from geoalign.io.atomic import atomic_write_text
from geoalign.io.lock import clear_orphan_runs, holds_only_bookkeeping, store_lock
from geoalign.io.meta import AERIAL_FILES, DATASET_YAML, DatasetMeta
from geoalign.io.raster import Raster, crs_string
from geoalign.io.store import DatasetStore, StoreWriter
from geoalign.progress import NullProgress, Progress

Bounds = tuple[float, float, float, float]
SPARSE_FRACTION = 0.05  # below this share of filled cells the grid is likely too fine for the points


@dataclass(frozen=True)
class ImportedAerial:
    """What ``import_aerial`` wrote, for the CLI's summary."""

    store: Path
    crs: str
    dsm_shape: tuple[int, int]  # (H, W)
    resolution: float
    extent: Bounds  # xmin, ymin, xmax, ymax in the store's CRS
    valid_fraction: float
    points_kept: int
    points_dropped: int
    rgb_shape: tuple[int, int] | None
    created_store: bool
    notes: list[str] = field(default_factory=list)


@dataclass
class _Dsm:
    """The DSM computed in memory, with its points when it came from LAS/LAZ."""

    raster: Raster
    points: np.ndarray | None = None
    classification: np.ndarray | None = None
    dropped: int = 0
    notes: list[str] = field(default_factory=list)


def expand_inputs(patterns: Sequence[str], what: str) -> list[Path]:
    """Paths from paths or globs, in order, each once; a pattern matching nothing is an error."""
    out: list[Path] = []
    for pattern in patterns:
        pattern = os.fspath(pattern)
        if glob.has_magic(pattern):
            found = sorted(glob.glob(pattern, recursive=True))
            if not found:
                raise GeoalignError(f"--{what} {pattern}: no file matches")
        elif Path(pattern).is_file():
            found = [pattern]
        else:
            raise GeoalignError(f"--{what} {pattern}: file not found")
        out += [Path(p) for p in found if Path(p) not in out]
    return out


def _dsm_kind(paths: list[Path]) -> str:
    """'points' or 'raster': one kind per import, so one rule builds the whole DSM."""
    kinds = set()
    for path in paths:
        suffix = path.suffix.lower()
        if suffix not in LAS_SUFFIXES + RASTER_SUFFIXES:
            raise GeoalignError(f"{path}: unsupported DSM format {suffix!r} (LAS/LAZ or GeoTIFF)")
        kinds.add("points" if suffix in LAS_SUFFIXES else "raster")
    if len(kinds) > 1:
        raise GeoalignError("--dsm mixes LAS/LAZ point tiles and GeoTIFF rasters; import one kind")
    return kinds.pop()


def _existing_meta(root: Path, crs: str | None, force: bool) -> DatasetMeta | None:
    """The store's metadata (None when there is none yet), after the --crs and --force checks."""
    if not (root / DATASET_YAML).is_file():
        if crs is None:
            raise GeoalignError(f"{root}: no dataset store yet; pass --crs (a projected CRS in metres) to create one")
        if root.exists() and not holds_only_bookkeeping(root):
            raise GeoalignError(f"{root} is not a dataset store (no {DATASET_YAML}) and not empty: name a new folder")
        check_store_crs(crs)
        return None
    meta = DatasetStore.open(root).meta
    if crs is not None and not same_crs(crs, meta.crs):
        raise GeoalignError(f"--crs {crs} differs from the store's {meta.crs}; leave --crs out to use the store's")
    if meta.aerial and not force:
        raise GeoalignError(f"{root} already has aerial products ({', '.join(meta.aerial)}); use --force to replace")
    return meta


def _points_dsm(
    paths: list[Path],
    store: pyproj.CRS,
    *,
    resolution: float,
    bounds: Bounds | None,
    options: dict[str, str | None],
    progress: Progress,
) -> _Dsm:
    points = read_tiles(paths, store, progress=progress, **options)
    if bounds is not None:
        grid = Grid.snap(bounds, resolution, points=False)
        outside = crop_points(points, grid)
    else:
        xyz = points.xyz
        grid = Grid.snap((*xyz[:, :2].min(axis=0), *xyz[:, :2].max(axis=0)), resolution, points=True)
        outside = 0
    if outside:
        points.notes.append(f"dropped {outside} point(s) outside --bounds")
    if not len(points.xyz):
        raise GeoalignError(f"{', '.join(p.name for p in paths)}: no points inside --bounds {bounds}")
    with progress.stage("rasterizing the DSM", 1) as bar:
        heights = rasterize_highest(points.xyz, grid)
        bar.advance()
    raster = Raster(heights, grid.transform, crs_string(store), float("nan"), ("height",))
    return _Dsm(raster, points.xyz, points.classification, points.dropped + outside, points.notes)


def _raster_dsm(
    paths: list[Path],
    store: pyproj.CRS,
    *,
    resolution: float,
    bounds: Bounds | None,
    options: dict[str, str | None],
    progress: Progress,
) -> _Dsm:
    sources = [read_dsm_tif(p, **options) for p in paths]
    if bounds is None:
        boxes = [footprint(s, store) for s in sources]
        bounds = (
            min(b[0] for b in boxes),
            min(b[1] for b in boxes),
            max(b[2] for b in boxes),
            max(b[3] for b in boxes),
        )
    grid = Grid.snap(bounds, resolution, points=False)
    with progress.stage("warping DSM rasters", len(sources)) as bar:
        heights = warp_dsm(sources, grid, store)
        bar.advance(len(sources))
    notes = [s.frame.note for s in sources if s.frame.note]
    return _Dsm(Raster(heights, grid.transform, crs_string(store), float("nan"), ("height",)), notes=notes)


def _finish_dsm(dsm: _Dsm, paths: list[Path], *, fill_gaps: bool) -> _Dsm:
    """Optional gap filling, then the refusal of a DSM without a single valid height."""
    heights = dsm.raster.data[0]
    if fill_gaps:
        heights, filled = fill_small_gaps(heights)
        dsm.notes.append(f"--fill-gaps filled {filled} empty cell(s)")
        dsm.raster = dataclasses.replace(dsm.raster, data=heights)
    if not np.isfinite(heights).any():
        names = ", ".join(p.name for p in paths)
        raise GeoalignError(f"{names}: DSM has no valid heights in the store's area {dsm.raster.bounds()}")
    share = float(np.isfinite(heights).mean())
    if dsm.points is not None and share < SPARSE_FRACTION:
        res = dsm.raster.resolution[0]
        dsm.notes.append(
            f"only {share:.1%} of the DSM's cells hold a height: the points are sparse for {res:g} m cells"
        )
    return dsm


def _check_staged(staging: Path, meta: DatasetMeta, present: tuple[str, ...]) -> None:
    """Run the store's own checks on the staged files, so a store we finish always opens."""
    problems: list[str] = []
    for kind, bands, dtype in (("dsm", 1, "float"), ("rgb", 3, "uint8")):
        if kind in present:
            problems += raster_problems(
                staging / AERIAL_FILES[kind], AERIAL_FILES[kind], meta.crs, bands=bands, dtype=dtype
            )
    if "dsm_points" in present:
        problems += laz_problems(staging / AERIAL_FILES["dsm_points"], AERIAL_FILES["dsm_points"], meta.crs)
    if problems:
        names = ", ".join(meta.provenance.get("aerial_sources", []))
        raise GeoalignError(f"{names}: the imported aerial products fail the store's checks: " + "; ".join(problems))


def _new_meta(root: Path, crs: str, dsm: Raster) -> DatasetMeta:
    """A store without runs around ``dsm``: origin at its centre (100 m) and median height (1 m)."""
    xmin, ymin, xmax, ymax = dsm.bounds()
    height = float(np.nanmedian(dsm.data[0]))
    origin = (float(np.round((xmin + xmax) / 2, -2)), float(np.round((ymin + ymax) / 2, -2)), float(np.round(height)))
    return DatasetMeta(
        name=root.resolve().name,
        crs=crs,
        origin=origin,
        T_vehicle_lidar=np.eye(4),
        lidar=None,
        runs=(),
        aerial=(),
        provenance={"generator": "geoalign import"},
    )


def _swap_in(root: Path, staging: Path, yaml_text: str) -> None:
    """Move ``staging/aerial`` to ``root/aerial`` and write dataset.yaml; on error undo both."""
    aerial, old = root / "aerial", root / f"aerial.old-{secrets.token_hex(4)}"
    had_old = aerial.exists()
    if had_old:
        os.rename(aerial, old)
    try:
        os.rename(staging / "aerial", aerial)
        atomic_write_text(root / DATASET_YAML, yaml_text)
    except BaseException:
        if aerial.exists():
            shutil.rmtree(aerial, ignore_errors=True)
        if had_old:
            os.rename(old, aerial)
        raise
    if had_old:
        shutil.rmtree(old, ignore_errors=True)


def _write_store(
    root: Path, meta: DatasetMeta, dsm: _Dsm, *, rgb: Raster | None, progress: Progress, created_root: bool
) -> None:
    """The products into a temporary folder in ``root``, then swapped in, dataset.yaml last; a
    store folder this import made is removed again when it fails."""
    staging = root / f".aerial-import-{secrets.token_hex(4)}"
    try:
        with progress.stage("writing aerial products", 1) as bar:
            writer = StoreWriter(staging)
            writer.write_dsm(dsm.raster)
            if rgb is not None:
                writer.write_rgb(rgb)
            if dsm.points is not None:
                writer.write_dsm_points(dsm.points, crs_string(meta.crs), classification=dsm.classification)
            present = (
                ("dsm",) + (("rgb",) if rgb is not None else ()) + (("dsm_points",) if dsm.points is not None else ())
            )
            _check_staged(staging, meta, present)
            updated = dataclasses.replace(meta, aerial=present)
            text = updated.to_yaml()
            DatasetMeta.from_yaml(text)  # what we write, we can read
            _swap_in(root, staging, text)
            bar.advance()
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if created_root and not (root / DATASET_YAML).is_file():
            shutil.rmtree(root, ignore_errors=True)


def _orthophoto(
    paths: list[Path], store: pyproj.CRS, clip: Bounds, *, source_crs: str | None, progress: Progress
) -> Raster | None:
    """The orthophotos warped into the store over the DSM's extent, None without any."""
    if not paths:
        return None
    with progress.stage("reading orthophotos", len(paths)) as bar:
        sources = []
        for path in paths:
            sources.append(read_rgb(path, source_crs=source_crs))
            bar.advance()
    with progress.stage("warping orthophotos", 1) as bar:
        ortho = warp_rgb(sources, store, clip)
        bar.advance()
    return ortho


def _summary(root: Path, meta: DatasetMeta, dsm: _Dsm, rgb: Raster | None, *, created: bool) -> ImportedAerial:
    heights = dsm.raster.data[0]
    return ImportedAerial(
        store=root,
        crs=meta.crs,
        dsm_shape=dsm.raster.shape,
        resolution=dsm.raster.resolution[0],
        extent=dsm.raster.bounds(),
        valid_fraction=float(np.isfinite(heights).mean()),
        points_kept=0 if dsm.points is None else len(dsm.points),
        points_dropped=dsm.dropped,
        rgb_shape=None if rgb is None else rgb.shape,
        created_store=created,
        notes=dsm.notes,
    )


def import_aerial(
    root: str | os.PathLike,
    *,
    crs: str | None,
    dsm: Sequence[str],
    rgb: Sequence[str] = (),
    source_crs: str | None = None,
    resolution: float = 0.5,
    bounds: Bounds | None = None,
    z_unit: str | None = None,
    fill_gaps: bool = False,
    force: bool = False,
    progress: Progress | None = None,
) -> ImportedAerial:
    """Import a DSM (``dsm``: LAS/LAZ tiles or GeoTIFFs, paths or globs) and orthophotos (``rgb``)
    into the store at ``root`` (created if absent, with CRS ``crs``); see the module docstring."""
    root, progress = Path(root), progress or NullProgress()
    if not (np.isfinite(resolution) and resolution > 0):
        raise GeoalignError(f"--resolution must be a positive number of metres, got {resolution}")
    meta = _existing_meta(root, crs, force)
    store_text = meta.crs if meta is not None else str(crs)
    store = check_store_crs(store_text, "--crs" if meta is None else "the store's CRS")
    dsm_paths, rgb_paths = expand_inputs(dsm, "dsm"), expand_inputs(rgb, "rgb")
    if not dsm_paths:
        raise GeoalignError("no DSM given: pass --dsm FILE (LAS/LAZ tiles or GeoTIFF)")
    build = _points_dsm if _dsm_kind(dsm_paths) == "points" else _raster_dsm
    options = {"source_crs": source_crs, "z_unit": z_unit}
    product = build(dsm_paths, store, resolution=resolution, bounds=bounds, options=options, progress=progress)
    product = _finish_dsm(product, dsm_paths, fill_gaps=fill_gaps)
    ortho = _orthophoto(rgb_paths, store, product.raster.bounds(), source_crs=source_crs, progress=progress)
    created = meta is None
    meta = meta if meta is not None else _new_meta(root, store_text, product.raster)
    names = [p.name for p in dsm_paths + rgb_paths]
    meta = dataclasses.replace(meta, provenance={**meta.provenance, "aerial_sources": names})
    made_root = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    with store_lock(root, "geoalign import aerial"):
        fresh = _existing_meta(root, store_text, force)  # another import may have changed the store since
        if fresh is None:
            clear_orphan_runs(root)  # run folders of a drive import killed before its dataset.yaml
        else:
            meta = dataclasses.replace(fresh, provenance={**fresh.provenance, "aerial_sources": names})
            created = False
        _write_store(root, meta, product, rgb=ortho, progress=progress, created_root=made_root and created)
    return _summary(root, meta, product, ortho, created=created)
