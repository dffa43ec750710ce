"""CRS handling for the aerial import: parse and check CRSs, split off the horizontal part, decide
the unit of heights, and move x, y into the store's CRS.

Horizontal coordinates go through pyproj (2D to 2D, ``always_xy``), which converts any linear or
angular unit the source CRS declares. Heights are only rescaled to metres, never shifted between
vertical datums: the store's CRS is 2D, so a DSM keeps the vertical datum of its source. The unit
of the heights comes, in this order, from ``z_unit`` (the user's override), the vertical axis of
the source CRS (a compound or 3D CRS), a unit the file declares apart from its CRS (a LAS file's
GeoTIFF VerticalUnitsGeoKey), and finally the horizontal unit (what LAS tools assume for state
plane feet) or metres for a geographic CRS. Every source but a vertical axis adds a note.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyproj
from pyproj.database import get_units_map

from geoalign.errors import GeoalignError

US_SURVEY_FOOT = 1200.0 / 3937.0
INTERNATIONAL_FOOT = 0.3048
Z_UNITS = {"m": 1.0, "ft": INTERNATIONAL_FOOT, "us-ft": US_SURVEY_FOOT}
_UNIT_LABELS = {1.0: "metres", INTERNATIONAL_FOOT: "international feet", US_SURVEY_FOOT: "US survey feet"}


@dataclass(frozen=True)
class SourceFrame:
    """How to bring one input's coordinates into the store: its horizontal CRS and height scale."""

    horizontal: pyproj.CRS
    z_factor: float  # metres per unit of the input's heights
    note: str | None = None  # set when the height unit did not come from a CRS


def parse_crs(text: object, what: str) -> pyproj.CRS:
    """``text`` as a pyproj CRS; ``what`` names where it came from in the error."""
    try:
        return pyproj.CRS.from_user_input(text)
    except (pyproj.exceptions.CRSError, TypeError) as exc:
        raise GeoalignError(f"{what}: invalid CRS {text!r} ({exc})") from exc


def check_store_crs(text: str, what: str = "--crs") -> pyproj.CRS:
    """The store's CRS, which must be 2D projected with metre axes: the pipeline works in metres,
    and heights stay in their sources' vertical datums (``what`` names where the CRS came from)."""
    crs = parse_crs(text, what)
    if not crs.is_projected or crs.is_compound or not _metre_axes(crs):
        raise GeoalignError(f"{what} {text}: a store's CRS must be a 2D projected CRS in metres (e.g. a UTM zone)")
    return crs


def _metre_axes(crs: pyproj.CRS) -> bool:
    return all(a.unit_name in ("metre", "meter") for a in crs.axis_info[:2])


def same_crs(a: pyproj.CRS | str, b: pyproj.CRS | str) -> bool:
    """pyproj equality of two CRS descriptions (what ``--crs`` must match)."""
    return bool(pyproj.CRS.from_user_input(a) == pyproj.CRS.from_user_input(b))


def horizontal_part(crs: pyproj.CRS) -> pyproj.CRS:
    """The 2D horizontal CRS of ``crs`` (a compound's first component, a 3D CRS made 2D)."""
    if crs.is_compound:
        horizontal = [c for c in crs.sub_crs_list if c.is_projected or c.is_geographic]
        if not horizontal:
            raise GeoalignError(f"compound CRS {crs.name} has no horizontal component")
        return horizontal[0].to_2d()
    return crs.to_2d() if len(crs.axis_info) > 2 else crs


def unit_label(factor: float) -> str:
    """A readable name for a unit of ``factor`` metres."""
    for known, label in _UNIT_LABELS.items():
        if abs(factor - known) < 1e-12:
            return label
    return f"units of {factor:g} m"


def source_frame(
    crs: pyproj.CRS, *, name: str, z_unit: str | None = None, declared_z: float | None = None
) -> SourceFrame:
    """The frame of input ``name`` in ``crs``; ``declared_z`` is a height unit the file states
    outside its CRS (metres per unit), ``z_unit`` the user's override."""
    horizontal = horizontal_part(crs)
    if not (horizontal.is_projected or horizontal.is_geographic):
        raise GeoalignError(f"{name}: CRS {crs.name} is neither projected nor geographic")
    if z_unit is not None:
        if z_unit not in Z_UNITS:
            raise GeoalignError(f"--z-unit {z_unit!r}: choose one of {', '.join(Z_UNITS)}")
        factor = Z_UNITS[z_unit]
        return SourceFrame(horizontal, factor, f"z of {name} taken in {unit_label(factor)} (--z-unit {z_unit})")
    vertical = [a for a in crs.axis_info if a.direction in ("up", "down")]
    if vertical:
        return SourceFrame(horizontal, float(vertical[0].unit_conversion_factor))
    if declared_z is not None:
        why = f"z of {name} taken in {unit_label(declared_z)} (its VerticalUnitsGeoKey): its CRS has no vertical part"
        return SourceFrame(horizontal, declared_z, why)
    if horizontal.is_geographic:
        why = f"z of {name} taken in metres: its CRS {horizontal.name} is geographic with no vertical CRS"
        return SourceFrame(horizontal, 1.0, why)
    factor = float(horizontal.axis_info[0].unit_conversion_factor)
    why = f"z of {name} taken in {unit_label(factor)} (its horizontal unit): no vertical CRS"
    return SourceFrame(horizontal, factor, why)


def xy_transformer(source: pyproj.CRS, store: pyproj.CRS) -> pyproj.Transformer:
    """Horizontal source-to-store transformer, x = easting/longitude first whatever the axis order."""
    return pyproj.Transformer.from_crs(source, store, always_xy=True)


def to_store_xy(
    transformer: pyproj.Transformer, x: np.ndarray, y: np.ndarray, *, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """x, y moved into the store's CRS; points pyproj cannot move (inf) are an error naming ``name``."""
    e, n = transformer.transform(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    e, n = np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64)
    bad = ~(np.isfinite(e) & np.isfinite(n))
    if bad.any():
        raise GeoalignError(
            f"{name}: {int(bad.sum())} of {bad.size} coordinates cannot be converted from "
            f"{transformer.source_crs.name if transformer.source_crs else '?'} to the store's CRS "
            "(outside its area of use, or a wrong --source-crs)"
        )
    return e, n


def epsg_unit_factor(code: int) -> float | None:
    """Metres per unit of the EPSG linear unit ``code`` (e.g. 9003, US survey foot), None if unknown."""
    units = get_units_map(auth_name="EPSG", category="linear")
    for unit in units.values():
        if unit.code == str(code):
            return float(unit.conv_factor)
    return None
