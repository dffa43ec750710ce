"""The stage skeleton (geoalign/io/stage.py): a stage is skipped only when every input digest and
its config are unchanged, writes all or nothing, and records report, config and meta."""

from __future__ import annotations

import json

import pytest
import yaml

import geoalign.io.digests as digests
from geoalign.io.digests import digest_files
from geoalign.io.stage import STAGES, Stage, digest_config


def make_stage(tmp_path, calls: list[str], inputs: dict[str, str], config: dict, fail: bool = False) -> Stage:
    def compute() -> int:
        calls.append("compute")
        return 41

    def write(result: int, folder) -> dict:
        (folder / "result.txt").write_text(str(result + 1))
        if fail:
            raise RuntimeError("disk on fire")
        return {"answer": result + 1}

    return Stage(out=tmp_path / "out", inputs=inputs, config=config, compute=compute, write=write)


def test_a_current_stage_is_reused_and_a_changed_input_or_config_rebuilds(tmp_path) -> None:
    data = tmp_path / "input.bin"
    data.write_bytes(b"a" * 1000)
    calls: list[str] = []

    def inputs(config: dict) -> dict[str, str]:
        return {"data": digest_files([data]), "config": digest_config(config)}

    config = {"section": {"k": 1}}
    first = make_stage(tmp_path, calls, inputs(config), config).run()
    assert not first.reused and first.report == {"answer": 42} and calls == ["compute"]
    again = make_stage(tmp_path, calls, inputs(config), config).run()
    assert again.reused and again.report == {"answer": 42} and calls == ["compute"]
    data.write_bytes(b"a" * 500 + b"b" + b"a" * 499)  # same size, one byte changed
    assert not make_stage(tmp_path, calls, inputs(config), config).run().reused
    other = {"section": {"k": 2}}
    assert not make_stage(tmp_path, calls, inputs(other), other).run().reused
    assert make_stage(tmp_path, calls, inputs(other), other).run().reused
    assert not make_stage(tmp_path, calls, inputs(other), other).run(force=True).reused
    assert calls == ["compute"] * 4


def test_a_later_setting_at_its_default_leaves_the_digest_as_stores_wrote_it() -> None:
    """``remap_weak`` came after stores were written: at its default (at any depth) the digest is
    the one without it, so those stores stay current; switched on, it is another config."""
    before = {"loops": {"registration": {"max_jump_m": 4.0}}, "every": [1, {"k": 2}]}
    at_default = {"loops": {"registration": {"max_jump_m": 4.0, "remap_weak": False}}, "every": [1, {"k": 2}]}
    switched = {"loops": {"registration": {"max_jump_m": 4.0, "remap_weak": True}}, "every": [1, {"k": 2}]}
    assert digest_config(at_default) == digest_config(before)
    assert digest_config(switched) != digest_config(before)


def test_outputs_report_config_meta_and_the_judge(tmp_path) -> None:
    config = {"graph": {"node_every": 2, "sizes": (1.0, 2.0)}}
    stage = make_stage(tmp_path, [], {"config": digest_config(config)}, config)
    outcome = stage.run(judge=lambda result, folder: {"truth_error": result / 1000})
    out = outcome.out
    assert (out / "result.txt").read_text() == "42"
    assert json.loads((out / "report.json").read_text()) == {"answer": 42, "truth_error": 0.041}
    assert yaml.safe_load((out / "config.yaml").read_text()) == {"graph": {"node_every": 2, "sizes": [1.0, 2.0]}}
    meta = json.loads((out / "meta.json").read_text())
    assert meta["report"]["truth_error"] == 0.041 and meta["inputs"] == stage.inputs and "numpy" in meta["versions"]


def test_a_failed_write_leaves_the_previous_output_alone(tmp_path) -> None:
    config: dict = {}
    make_stage(tmp_path, [], {"v": "1"}, config).run()
    with pytest.raises(RuntimeError, match="disk on fire"):
        make_stage(tmp_path, [], {"v": "2"}, config, fail=True).run()
    assert json.loads((tmp_path / "out" / "meta.json").read_text())["inputs"] == {"v": "1"}
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no half-written folder beside it


def test_every_stage_has_one_place_in_a_store() -> None:
    places = [spec.relative for spec in STAGES.values()]
    assert len(set(places)) == len(places) == 3
    assert {spec.kind for spec in STAGES.values()} == {"graphs", "aligned"}


def test_numpy_values_in_a_config_are_written_as_plain_yaml(tmp_path) -> None:
    import numpy as np

    config = {"registration": {"sigma_floor_rot_rad": np.deg2rad(0.05), "counts": np.array([1, 2])}}
    out = make_stage(tmp_path, [], {}, config).run().out
    assert yaml.safe_load((out / "config.yaml").read_text()) == {
        "registration": {"sigma_floor_rot_rad": pytest.approx(np.deg2rad(0.05)), "counts": [1, 2]}
    }


def test_a_byte_changed_in_the_middle_of_a_large_file_changes_its_digest(tmp_path, monkeypatch) -> None:
    big = tmp_path / "points.bin"
    big.write_bytes(bytes(5 << 20))  # 5 MiB of zeros: the old digest read only its first and last MiB
    before = digest_files([big], store_root=tmp_path)
    hashed = []
    real = digests.content_sha256
    monkeypatch.setattr(digests, "content_sha256", lambda p: hashed.append(p) or real(p))
    assert digest_files([big], store_root=tmp_path) == before and hashed == []  # cached: a stat, no read
    with open(big, "r+b") as fh:
        fh.seek(5 << 19)
        fh.write(b"\x01")
    assert digest_files([big], store_root=tmp_path) != before and hashed == [big]
