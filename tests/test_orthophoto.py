"""The orthophoto aligned to the drives: known shifts of painted lines, the aperture of a road
with lines along it, outlier windows, and on the tiny world against the simulator's truth."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.ndimage import shift as shifted

from geoalign import api
from geoalign.align.correction_field import FieldGrid
from geoalign.align.orthophoto import (
    OrthophotoConfig,
    TileShift,
    align_orthophoto,
    shift_field,
    tile_shifts,
)
from geoalign.errors import GeoalignError
from geoalign.evaluate.truth.labels import truth_se2
from geoalign.graph.stage import read_trajectories
from geoalign.io.raster import Raster, write_raster
from geoalign.localize import se2
from geoalign.localize.config import localizer_preset
from geoalign.localize.infer import load_localizer
from geoalign.localize.train import train

CELL = 0.3


def painted_ground(rng: np.random.Generator, size: int, along_x_only: bool = False) -> np.ndarray:
    """Asphalt with paint: lines and dashes of a few cells' width, in both directions or along x."""
    img = np.full((size, size), 20.0)
    for _ in range(size * size // 2500):
        r, c = rng.integers(0, size, 2)
        length, width = rng.integers(8, 60), rng.integers(1, 3)
        if along_x_only or rng.random() < 0.5:
            img[r : r + width, c : c + length] = 200.0  # a line along x (columns)
        else:
            img[r : r + length, c : c + width] = 200.0
    return img


def windows_of(intensity: np.ndarray, luminance: np.ndarray, **kw) -> list[TileShift]:
    grid = FieldGrid(0.0, 0.0, CELL, intensity.shape)
    return tile_shifts(intensity, np.ones_like(intensity), luminance, grid, OrthophotoConfig(cell_m=CELL, **kw))


def test_a_known_shift_of_painted_lines_is_recovered_in_every_window():
    """The orthophoto shows the ground 0.45 m east and 0.3 m south of where the drives see it,
    with its own contrast (paint darker than the asphalt around it: gradients do not care)."""
    rng = np.random.default_rng(3)
    lidar = painted_ground(rng, 600)
    true = np.array([0.45, -0.30])  # x, y in metres
    ortho = 255.0 - shifted(lidar, (true[1] / CELL, true[0] / CELL), order=1, mode="nearest")
    tiles = windows_of(lidar, ortho)
    accepted = [t for t in tiles if t.accepted]
    assert len(accepted) >= 0.8 * len(tiles) > 10
    err = np.array([t.shift for t in accepted]) - true
    assert np.abs(err).max() < 0.06  # sub-cell: a fifth of the 0.3 m cell


def test_lines_along_the_road_fix_only_the_offset_across_it():
    rng = np.random.default_rng(4)
    lidar = painted_ground(rng, 600, along_x_only=True)
    ortho = shifted(lidar, (0.2 / CELL, 0.0), order=1, mode="nearest")
    tiles = windows_of(lidar, ortho, min_margin=-1.0)  # the margin test would reject the ridge
    info = np.array([t.information for t in tiles if np.isfinite(t.peak)])
    # information along the lines (x) is a small fraction of that across them (y)
    assert np.median(info[:, 0, 0] / info[:, 1, 1]) < 0.1


def _tile(x: float, y: float, shift: tuple[float, float]) -> TileShift:
    return TileShift(np.array([x, y]), np.array(shift), np.eye(2), 0.8, 0.2, 1.0, True, "")


def test_a_window_its_neighbours_contradict_is_dropped_and_the_field_follows_them():
    tiles = [_tile(x, y, (0.5, -0.2)) for x in range(0, 200, 25) for y in range(0, 200, 25)]
    tiles[20] = _tile(*tiles[20].centre, (2.5, 1.5))  # a wrong peak
    field, marked = shift_field(tiles, (0.0, 0.0, 200.0, 200.0), OrthophotoConfig())
    assert not marked[20].accepted and "contradicted" in marked[20].reason
    assert sum(t.accepted for t in marked) == len(tiles) - 1
    np.testing.assert_allclose(field.displacement(tiles[20].centre[None])[0, :2], (-0.5, 0.2), atol=1e-6)
    # windows that all measure only y (roads one way) still give a regular field
    ridge = [dataclasses.replace(t, information=np.diag([0.0, 1.0])) for t in tiles]
    field, _ = shift_field(ridge, (0.0, 0.0, 200.0, 200.0), OrthophotoConfig())
    assert np.isfinite(field.d).all()
    with pytest.raises(GeoalignError, match="invalid OrthophotoConfig"):
        OrthophotoConfig(search_m=30.0)
    with pytest.raises(GeoalignError, match="no orthophoto window"):
        shift_field(
            [dataclasses.replace(t, accepted=False) for t in tiles], (0.0, 0.0, 200.0, 200.0), OrthophotoConfig()
        )


def test_vehicle_to_map_aligns_the_orthophoto_to_its_poses(tiny_staged):
    """Against the truth: the orthophoto as delivered is off the DSM's frame by its own
    misregistration; aligned to the map-consistent poses it is a fraction of that."""
    folder = tiny_staged.root / "aligned" / "vehicle_to_map"
    report = json.loads((folder / "report.json").read_text())
    assert report["orthophoto_aligned"] and report["orthophoto_windows_accepted"] > 10
    assert report["orthophoto_unaligned_rms_m"] > 0.15
    # tiny seeds 0-34: 0.05-0.14 m from 0.13-1.15 m (docs/notes/orthophoto.md)
    assert report["orthophoto_residual_rms_m"] < min(0.2, 0.6 * report["orthophoto_unaligned_rms_m"])
    for name in ("rgb.tif", "orthophoto_shift.tif", "orthophoto_windows.parquet", "orthophoto.png"):
        assert (folder / name).is_file()


def test_labels_and_truth_carry_the_aligned_orthophoto(tiny_staged, tmp_path):
    delivered = tiny_staged.read_rgb()
    labels = api.resolve_labels(tiny_staged, "vehicle-to-map", "rgb+dsm")
    assert labels.orthophoto == "vehicle-to-map" and labels.rgb is not None
    assert labels.rgb.shape == delivered.shape and not np.array_equal(labels.rgb.data, delivered.data)
    assert api.resolve_labels(tiny_staged, "vehicle-to-map", "dsm").rgb is None
    # the same poses with the delivered orthophoto are another training's inputs
    assert labels.digest() != dataclasses.replace(labels, orthophoto="delivered").digest()
    assert api.resolve_labels(tiny_staged, "none", "rgb").orthophoto == "delivered"
    # the truth on the aligned orthophoto follows the DSM, whatever the modality
    truth = api.resolve_labels(tiny_staged, "truth", "rgb", orthophoto="vehicle-to-map")
    assert truth.name == "truth-dsm" and np.array_equal(truth.rgb.data, labels.rgb.data)
    assert api.resolve_labels(tiny_staged, "truth", "rgb").name == "truth-rgb"
    # ... and so does the truth an evaluation or a track scores against
    run = tiny_staged.run_names[0]
    t, T = truth.runs[run].t, truth.runs[run].T_map_vehicle
    scored = truth_se2(tiny_staged, truth, "rgb", np.full(len(t), run), t)
    np.testing.assert_allclose(scored, se2.from_se3(T), atol=1e-6)
    in_rgb = truth_se2(tiny_staged, api.resolve_labels(tiny_staged, "truth", "rgb"), "rgb", np.full(len(t), run), t)
    assert np.sqrt(np.mean((in_rgb - scored)[:, :2] ** 2)) > 0.1  # the orthophoto's own frame is elsewhere
    # a model remembers the orthophoto it was trained on, so it is judged on it
    cfg = localizer_preset("tiny", steps=2, val_every=2, checkpoint_every=2)
    trained = train(tiny_staged, labels, "rgb", cfg, tmp_path / "model")
    assert load_localizer(trained.model_path.parent).orthophoto == "vehicle-to-map"
    assert api.model_orthophoto(load_localizer(trained.model_path.parent)) == "vehicle-to-map"


def test_an_orthophoto_with_nothing_to_match_is_left_as_delivered(tiny_staged, tmp_path, copy_store):
    store = copy_store(tiny_staged, tmp_path / "world", stages=True)
    rgb = store.read_rgb()
    blank = Raster(np.full_like(rgb.data, 128), rgb.transform, rgb.crs, rgb.nodata, rgb.band_names)
    write_raster(store.root / "aerial" / "rgb.tif", blank)
    poses = {tr.run: (tr.t, tr.T) for tr in read_trajectories(store, "vehicle-to-map")}
    result = align_orthophoto(store, poses)
    assert result.field is None and "no orthophoto window" in result.reason
    assert result.report()["orthophoto_aligned"] is False


def test_a_warp_composed_onto_a_start_moves_a_point_by_both_in_turn():
    from geoalign.align.orthophoto import composed
    from geoalign.displacement import DisplacementField

    xs = np.arange(0.0, 101.0, 4.0)
    gx, gy = np.meshgrid(xs, xs)
    first = DisplacementField(0.0, 0.0, 4.0, np.stack([0.01 * gy, 0.3 + 0 * gx, 0 * gx]))  # a shear
    then = DisplacementField(0.0, 0.0, 4.0, np.stack([0 * gx, 0.02 * gx, 0 * gx]))
    a = np.array([[20.0, 40.0], [64.0, 12.0]])
    moved = a + first.displacement(a)[:, :2]
    expected = moved + then.displacement(moved)[:, :2]
    np.testing.assert_allclose(a + composed(first, then).displacement(a)[:, :2], expected, atol=1e-9)
