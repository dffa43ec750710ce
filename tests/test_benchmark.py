"""The ablation benchmark on the tiny world: tables and figures are written, and an interrupted
benchmark resumes at the model it had not finished."""

from __future__ import annotations

import csv
import dataclasses
import shutil

import numpy as np
import pytest
from conftest import STAGED_GRAPH

import geoalign.api as api
import geoalign.evaluate.benchmark_plan as plan_module
from geoalign.configs import StageConfigs
from geoalign.errors import GeoalignError
from geoalign.evaluate.benchmark import run_benchmark
from geoalign.evaluate.benchmark_plan import METHODS, BenchmarkPlan
from geoalign.parallel import ExecutorConfig

# every label source, one modality: three models and the baseline
PLAN = BenchmarkPlan(world="tiny", localizer="tiny", methods=METHODS, modalities=("dsm",), steps=2, max_eval_samples=8)
CONFIGS = StageConfigs(graph=STAGED_GRAPH)
MODELS = [("none", "dsm"), ("map-to-vehicle", "dsm"), ("vehicle-to-map", "dsm"), ("baseline", "dsm")]


@pytest.fixture(scope="module")
def finished(tiny_staged, tmp_path_factory, copy_store):
    """The benchmark on a copy of the staged store: its graph and alignments are current, so only
    the models are trained (the stages' own tests run them)."""
    out = tmp_path_factory.mktemp("bench")
    world = copy_store(tiny_staged, out / "world", stages=True).root
    stages = [
        world / "graphs" / "self_consistent",
        world / "aligned" / "vehicle_to_map",
        world / "aligned" / "map_to_vehicle",
    ]
    written = [(s / "report.json").stat().st_mtime_ns for s in stages]
    result = run_benchmark(out, PLAN, configs=CONFIGS)
    assert [(s / "report.json").stat().st_mtime_ns for s in stages] == written  # current stages are not redone
    return out, result


def test_tables_and_figures_are_written(finished):
    out, result = finished
    assert [(m.method, m.modality) for m in result.models] == MODELS
    md = (out / "benchmark.md").read_text()
    for method, _ in MODELS[:3]:
        assert f"| {method} | dsm |" in md
    assert "NCC baseline" in md and "0.9-1.0" in md and "0.27-0.30" in md  # the reference beside ours
    rows = list(csv.DictReader((out / "benchmark.csv").open()))
    assert [(r["labels"], r["modality"]) for r in rows] == MODELS and all(float(r["rms_lateral_m"]) >= 0 for r in rows)
    # the label error of each source against the truth: alignment removes most of the GNSS-vs-map offset
    assert set(result.alignment) == {"none", "map-to-vehicle", "vehicle-to-map"}
    assert result.alignment["none"]["rms_m"] > 0.2
    assert result.alignment["vehicle-to-map"]["rms_m"] < 0.25 * result.alignment["none"]["rms_m"]
    assert result.alignment["map-to-vehicle"]["rms_m"] < 0.5 * result.alignment["none"]["rms_m"]
    errors = np.load(out / "results" / "none-dsm.npz")["errors"]
    assert errors.shape == (result.models[0].metrics["n"], 3)
    assert np.isclose(np.sqrt(np.mean(errors[:, 1] ** 2)), result.models[0].metrics["lateral"]["rms_m"])
    for name in ("error_cdf.png", "examples/underpass.png", "examples/typical.png"):
        assert (out / "figures" / name).is_file(), name


def test_an_interrupted_benchmark_resumes_at_the_unfinished_model(finished, monkeypatch):
    out, _ = finished
    (out / "results" / "vehicle-to-map-dsm.json").unlink()  # as if interrupted while evaluating model 3
    calls = []
    real = api.evaluate_localizer

    def counting(**kwargs):
        calls.append(str(kwargs["model"]))
        return real(**kwargs)

    monkeypatch.setattr(api, "evaluate_localizer", counting)
    result = run_benchmark(out, PLAN, configs=CONFIGS)
    assert [c.split("/")[-1] for c in calls] == ["vehicle-to-map-dsm"]  # the others and the baseline were reused
    assert len(result.models) == 4 and (out / "results" / "vehicle-to-map-dsm.json").is_file()


@pytest.mark.parametrize("executor", ["local", "ray"])
def test_models_side_by_side_give_the_same_results(finished, tmp_path, executor):
    """Two at a time in the local pool's processes or as tasks on a local Ray (num_cpus=2)."""
    out, serial = finished
    shutil.copytree(
        out / "world", tmp_path / "world", symlinks=True
    )  # with its graph and alignments: reused, not redone
    where = ExecutorConfig(kind=executor, workers=2)
    parallel = run_benchmark(
        tmp_path, dataclasses.replace(PLAN, jobs=2, baseline=False, executor=where), configs=CONFIGS
    )
    learned = [m for m in serial.models if m.method != "baseline"]
    assert len(parallel.models) == len(learned) == 3
    for a, b in zip(learned, parallel.models, strict=True):
        assert (a.method, a.modality) == (b.method, b.modality)
        # seeded training and evaluation: the same numbers in a worker (to float rounding)
        assert _flat(a.metrics).keys() == _flat(b.metrics).keys()
        for key, value in _flat(a.metrics).items():
            assert np.isclose(value, _flat(b.metrics)[key], rtol=1e-5, atol=1e-7), key


def _flat(d: dict, prefix: str = "") -> dict[str, float]:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": float(v)})
    return out


def test_a_bad_plan_is_refused():
    with pytest.raises(GeoalignError, match="unknown method"):
        BenchmarkPlan(methods=("best",))
    with pytest.raises(GeoalignError, match="at least one"):
        BenchmarkPlan(modalities=())
    with pytest.raises(GeoalignError, match="jobs"):
        BenchmarkPlan(jobs=0)
    assert plan_module.default_localizer("tiny") == "tiny"
