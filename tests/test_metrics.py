"""Localization metrics: known errors give known numbers; the vehicle-frame decomposition."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from geoalign.errors import GeoalignError
from geoalign.evaluate.metrics import (
    localization_metrics,
    markdown_table,
    vehicle_frame_errors,
    write_metrics_json,
)


def test_known_errors_give_known_rms_percentiles_and_recall() -> None:
    lon = np.array([0.05, -0.2, 0.4, 0.0, 2.0])
    lat = np.array([0.0, 0.0, -0.3, 0.6, 0.0])
    yaw = np.radians([1.0, -1.0, 1.0, -1.0, 3.0])
    m = localization_metrics(np.column_stack([lon, lat, yaw]))
    assert m["n"] == 5
    assert m["longitudinal"]["rms_m"] == pytest.approx(math.sqrt((0.05**2 + 0.04 + 0.16 + 4.0) / 5))
    # |lon| sorted: 0, .05, .2, .4, 2 -> P50 = 0.2; P99 interpolates between 0.4 and 2 at 0.96
    assert m["longitudinal"]["p50_m"] == pytest.approx(0.2)
    assert m["longitudinal"]["p99_m"] == pytest.approx(0.4 + 0.96 * 1.6)
    assert m["lateral"]["p50_m"] == pytest.approx(0.0)
    assert m["yaw"]["rms_deg"] == pytest.approx(math.sqrt((4 * 1.0 + 9.0) / 5))
    assert m["yaw"]["p50_deg"] == pytest.approx(1.0)
    # horizontal: 0.05, 0.2, 0.5, 0.6, 2.0
    assert m["recall"] == {"0.1m": 0.2, "0.3m": 0.4, "0.5m": 0.6, "1m": 0.8}


def test_decomposition_for_a_vehicle_heading_north() -> None:
    truth = np.array([[10.0, 20.0, math.pi / 2]])  # heading 90°: forward is +y (north), left is -x
    est = np.array([[10.0 - 0.3, 20.0 + 0.5, math.pi / 2 + math.radians(0.5)]])
    err = vehicle_frame_errors(truth, est)[0]
    assert err[0] == pytest.approx(0.5)  # longitudinal: along +y
    assert err[1] == pytest.approx(0.3)  # lateral: towards -x, which is the vehicle's left
    assert math.degrees(err[2]) == pytest.approx(0.5)


def test_transforms_and_yaw_wrap() -> None:
    def pose(x: float, y: float, yaw: float) -> np.ndarray:
        T = np.eye(4)
        T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        T[:2, 3] = x, y
        return T

    truth = np.stack([pose(0, 0, math.pi - 0.01)])
    est = np.stack([pose(1.0, 0, -math.pi + 0.01)])
    err = vehicle_frame_errors(truth, est)[0]
    assert err[0] == pytest.approx(-math.cos(0.01))  # heading ~180°: +x is backwards
    assert err[2] == pytest.approx(0.02)


def test_table_and_json(tmp_path) -> None:
    m = localization_metrics(np.array([[0.1, 0.1, 0.01], [0.2, -0.1, -0.01]]))
    table = markdown_table({"ours": m})
    assert table.count("\n") == 3 and "| ours | 2 |" in table and "R@0.3m" in table
    write_metrics_json(tmp_path / "m.json", m)
    assert json.loads((tmp_path / "m.json").read_text())["lateral"]["rms_m"] == pytest.approx(0.1)
    assert not list(tmp_path.glob("*.partial-*"))


def test_bad_input_is_a_clear_error() -> None:
    with pytest.raises(GeoalignError, match="non-empty"):
        localization_metrics(np.zeros((0, 3)))
    with pytest.raises(GeoalignError, match="NaN"):
        localization_metrics(np.array([[np.nan, 0, 0]]))
    with pytest.raises(GeoalignError, match="differ in length"):
        vehicle_frame_errors(np.zeros((2, 3)), np.zeros((3, 3)))
