"""Stage config files: the shipped template changes nothing, a stage's written config reads back
to the same settings, and a nested section keeps the stage's own defaults."""

from __future__ import annotations

from importlib import resources

import pytest
import yaml

from geoalign.config import to_dict
from geoalign.configs import StageConfigs, read_config_file
from geoalign.errors import GeoalignError
from geoalign.localize.config import PRESETS, LocalizerConfig, localizer_preset


def test_the_template_preset_is_the_defaults() -> None:
    path = resources.files("geoalign.presets").joinpath("stages.yaml")
    assert read_config_file(str(path)) == StageConfigs()


def test_a_written_config_reads_back_to_the_same_settings(tmp_path) -> None:
    configs = read_config_file(None)
    sections = {
        "graph": to_dict(configs.graph),
        "vehicle_to_map": to_dict(configs.vehicle_to_map),
        "map_to_vehicle": to_dict(configs.map_to_vehicle),
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(sections))
    assert read_config_file(path) == configs


def test_a_nested_section_starts_from_the_stage_default(tmp_path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("vehicle_to_map:\n  registration:\n    num_threads: 1\nmap_to_vehicle:\n  tile_m: 40.0\n")
    configs = read_config_file(path)
    # vehicle-to-map's registration gate differs from RegistrationConfig's default (3 m, not 2 m)
    assert configs.vehicle_to_map.registration.num_threads == 1
    assert (
        configs.vehicle_to_map.registration.max_jump_m == StageConfigs().vehicle_to_map.registration.max_jump_m == 3.0
    )
    assert configs.map_to_vehicle.tile_m == 40.0 and configs.graph == StageConfigs().graph


def test_bad_config_files_name_the_problem(tmp_path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("graph:\n  loops:\n    enabled: false\n    radius: 3\n")
    with pytest.raises(GeoalignError, match=r"unknown config key\(s\) \['radius'\] in .*graph\.loops"):
        read_config_file(path)
    path.write_text("graph: 3\n")
    with pytest.raises(GeoalignError, match="graph: expected a mapping"):
        read_config_file(path)
    path.write_text("- graph\n")
    with pytest.raises(GeoalignError, match="expected sections"):
        read_config_file(path)
    path.write_text("vehicle_to_map:\n  every: often\n")
    with pytest.raises(GeoalignError, match=r"vehicle_to_map\.every: expected a number, got 'often'"):
        read_config_file(path)
    path.write_text("graph:\n  loops:\n    enabled: 1\n")
    with pytest.raises(GeoalignError, match=r"loops\.enabled: expected true or false"):
        read_config_file(path)


def test_numbers_yaml_reads_as_strings_are_numbers(tmp_path) -> None:
    """YAML 1.1 reads 2e-3 (no dot) as a string; as a number field it is the number."""
    path = tmp_path / "c.yaml"
    path.write_text("map_to_vehicle:\n  tile_m: 4e1\n")
    assert read_config_file(path).map_to_vehicle.tile_m == 40.0
    assert LocalizerConfig.from_dict({"lr": "2e-3", "steps": 900.0}).lr == 0.002
    with pytest.raises(GeoalignError, match=r"localizer\.steps: expected a whole number"):
        LocalizerConfig.from_dict({"steps": 1.5})


def test_localizer_presets_load_from_their_files() -> None:
    assert set(PRESETS) == {"tiny", "demo", "city"}
    assert localizer_preset("tiny").grid_m == 0.8 and localizer_preset("city").grid_m == 0.2
    assert localizer_preset("tiny", steps=7).steps == 7
    with pytest.raises(GeoalignError, match="unknown localizer preset 'huge'"):
        localizer_preset("huge")


def test_tracker_settings_from_a_mapping() -> None:
    from geoalign.track.config import TrackerConfig

    cfg = TrackerConfig.from_dict({"lost_after": 5, "verify_probability": "9e-1"})
    assert cfg.lost_after == 5 and cfg.verify_probability == pytest.approx(0.9)
    with pytest.raises(GeoalignError, match=r"unknown config key\(s\) \['gate'\] in tracker"):
        TrackerConfig.from_dict({"gate": 3})
    with pytest.raises(GeoalignError, match="tracker.lost_after: expected a whole number"):
        TrackerConfig.from_dict({"lost_after": 2.5})
    with pytest.raises(GeoalignError, match="verify_probability must lie in"):
        TrackerConfig.from_dict({"verify_probability": 0.999})  # past the gate's 0.997
