"""Inputs of ``geoalign register``: georeferenced point clouds (LAS/LAZ/PLY/PCD) and DSM GeoTIFFs,
with their CRSs resolved and moved into one working frame in metres.

A CRS comes from the file (a LAS header's WKT or GeoTIFF record, a GeoTIFF's CRS), else from
``--source-crs``; neither is one error naming the file. The working CRS is the target's horizontal
CRS when it is projected in metres, else the UTM zone of the data (a target in feet or degrees);
x, y are moved with pyproj and heights rescaled to metres (``geoalign.ingest.crs``), never shifted
between vertical datums: the registration solves the vertical offset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyproj
import rasterio
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info
from rasterio.errors import RasterioError

from geoalign.errors import GeoalignError
from geoalign.ingest.aerial_points import declared_z_unit
from geoalign.ingest.crs import horizontal_part, parse_crs, source_frame, to_store_xy, xy_transformer
from geoalign.io.pointcloud import read_las_data, read_ply_xyz
from geoalign.io.raster import Raster, crs_string

CLOUD_SUFFIXES = (".las", ".laz", ".ply", ".pcd")
RASTER_SUFFIXES = (".tif", ".tiff")
# a band with one of these names is the height; otherwise band 1
HEIGHT_BAND_NAMES = ("dsm", "height", "heights", "elevation", "z", "nap", "band1")


@dataclass(frozen=True)
class Cloud:
    """Points as read, with their CRS and what is known about their height unit."""

    xyz: np.ndarray  # (N, 3) in the file's units
    crs: pyproj.CRS
    declared_z: float | None  # metres per z unit stated outside the CRS (LAS VerticalUnitsGeoKey)
    classification: np.ndarray | None  # ASPRS classes (LAS) or None
    name: str


def read_cloud(path: Path, source_crs: str | None) -> Cloud:
    """A LAS/LAZ/PLY/PCD point cloud and its CRS (the file's, else ``source_crs``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise GeoalignError(f"{path}: not a point cloud ({', '.join(CLOUD_SUFFIXES)})")
    if not path.is_file():
        raise GeoalignError(f"point cloud not found: {path}")
    crs, declared, classes = None, None, None
    if suffix in (".las", ".laz"):
        las = read_las_data(path)
        try:
            crs = las.header.parse_crs(prefer_wkt=True)
        except Exception as exc:  # laspy surfaces pyproj and VLR errors in several types
            raise GeoalignError(f"{path}: unreadable CRS record in the LAS header ({exc})") from exc
        declared = declared_z_unit(las.header) if crs is None or not crs.is_compound else None
        xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
        classes = np.asarray(las.classification, dtype=np.uint8)
        keep = ~np.isin(classes, (7, 18))  # ASPRS noise
        xyz, classes = xyz[keep], classes[keep]
    elif suffix == ".ply":
        xyz = read_ply_xyz(path)
    else:
        xyz = read_pcd_xyz(path)
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if crs is None:
        if source_crs is None:
            raise GeoalignError(f"{path}: has no CRS record; pass --source-crs")
        crs = parse_crs(source_crs, "--source-crs")
    if not len(xyz):
        raise GeoalignError(f"{path}: no points")
    return Cloud(xyz=xyz, crs=crs, declared_z=declared, classification=classes, name=path.name)


def read_pcd_xyz(path: Path) -> np.ndarray:
    """x, y, z (N,3) of a PCD file (ascii or binary; binary_compressed is refused)."""
    with open(path, "rb") as fh:
        header: dict[str, list[str]] = {}
        while True:
            raw = fh.readline()
            if not raw:
                raise GeoalignError(f"{path}: PCD header has no DATA line")
            words = raw.decode("ascii", errors="replace").split()
            if not words or words[0].startswith("#"):
                continue
            header[words[0].upper()] = words[1:]
            if words[0].upper() == "DATA":
                break
        body = fh.read()
    fields = header.get("FIELDS", [])
    if not all(f in fields for f in ("x", "y", "z")):
        raise GeoalignError(f"{path}: PCD has no x, y, z fields")
    sizes = [int(s) for s in header.get("SIZE", [])]
    types = header.get("TYPE", [])
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    n = int(header.get("POINTS", header.get("WIDTH", ["0"]))[0])
    mode = header["DATA"][0].lower()
    if mode == "ascii":
        values = np.loadtxt(body.decode("ascii").splitlines(), ndmin=2)
        cols = np.cumsum([0] + counts)[:-1]
        return np.column_stack([values[:, cols[fields.index(a)]] for a in "xyz"]).astype(np.float64)
    if mode != "binary":
        raise GeoalignError(f"{path}: PCD DATA {mode} is not supported (need ascii or binary)")
    kinds = {"F": "f", "I": "i", "U": "u"}
    dtype = np.dtype([(f, f"<{kinds[t]}{s}", (c,)) for f, s, t, c in zip(fields, sizes, types, counts)])
    if len(body) < n * dtype.itemsize:
        raise GeoalignError(f"{path}: PCD file is truncated")
    rec = np.frombuffer(body, dtype=dtype, count=n)
    return np.column_stack([rec[a][:, 0] for a in "xyz"]).astype(np.float64)


def read_dsm(path: Path, source_crs: str | None) -> Raster:
    """A DSM GeoTIFF (float, NaN = nodata) with its CRS (the file's, else ``source_crs``)."""
    path = Path(path)
    if not path.is_file():
        raise GeoalignError(f"DSM not found: {path}")
    try:
        with rasterio.Env(GDAL_PAM_ENABLED="NO"), rasterio.open(path) as ds:
            names = [d.lower() if d else f"band{i + 1}" for i, d in enumerate(ds.descriptions)]
            band = next((names.index(n) for n in HEIGHT_BAND_NAMES if n in names), 0)
            data = ds.read(band + 1).astype(np.float32)
            transform, crs, nodata = ds.transform, ds.crs, ds.nodata
    except RasterioError as exc:
        raise GeoalignError(f"{path}: not a readable GeoTIFF ({exc})") from exc
    if crs is None:
        if source_crs is None:
            raise GeoalignError(f"{path}: GeoTIFF has no CRS; pass --source-crs")
        crs_text = crs_string(parse_crs(source_crs, "--source-crs"))
    else:
        crs_text = crs_string(crs.to_wkt())
    if nodata is not None and not np.isnan(nodata):
        data[data == nodata] = np.nan
    if not np.isfinite(data).any():
        raise GeoalignError(f"{path}: the DSM holds no valid pixel")
    return Raster(data=data[None], transform=transform, crs=crs_text, nodata=float("nan"), band_names=("dsm",))


def metric_horizontal(crs: pyproj.CRS) -> bool:
    """A projected CRS whose horizontal axes are metres."""
    h = horizontal_part(crs)
    return bool(h.is_projected and all(a.unit_name in ("metre", "meter") for a in h.axis_info[:2]))


def working_crs(target: pyproj.CRS, lonlat: tuple[float, float]) -> pyproj.CRS:
    """The target's horizontal CRS when projected in metres, else the UTM zone at ``lonlat``."""
    if metric_horizontal(target):
        return horizontal_part(target)
    lon, lat = lonlat
    found = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    if not found:
        raise GeoalignError(f"no UTM zone for lon {lon:.4f}, lat {lat:.4f}")
    return pyproj.CRS.from_epsg(int(found[0].code))


def lonlat_of(xyz: np.ndarray, crs: pyproj.CRS) -> tuple[float, float]:
    """The median point of ``xyz`` in longitude, latitude."""
    h = horizontal_part(crs)
    x, y = np.median(xyz[:, 0]), np.median(xyz[:, 1])
    lon, lat = pyproj.Transformer.from_crs(h, "EPSG:4326", always_xy=True).transform(x, y)
    return float(lon), float(lat)


def cloud_in(cloud: Cloud, work: pyproj.CRS) -> tuple[np.ndarray, str | None]:
    """The cloud's points in ``work`` (x, y) and metres (z), and a note on an assumed height unit."""
    frame = source_frame(cloud.crs, name=cloud.name, declared_z=cloud.declared_z)
    e, n = to_store_xy(xy_transformer(frame.horizontal, work), cloud.xyz[:, 0], cloud.xyz[:, 1], name=cloud.name)
    return np.column_stack([e, n, cloud.xyz[:, 2] * frame.z_factor]), frame.note
