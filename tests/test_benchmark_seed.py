"""``geoalign benchmark --seed N --executor local|ray``: the world's seed picks (and names) the
benchmark folder, a store of another seed is refused, and the executor reaches the stages."""

from __future__ import annotations

import dataclasses
import json

import pytest
from typer.testing import CliRunner

import geoalign.api as api
from geoalign.configs import StageConfigs
from geoalign.errors import GeoalignError
from geoalign.evaluate.benchmark import run_benchmark, world_seed
from geoalign.evaluate.benchmark_plan import BenchmarkPlan, seed_folder
from geoalign.graph.config import GraphConfig
from geoalign.parallel import ExecutorConfig

QUICK = StageConfigs(graph=GraphConfig(node_every=4))  # a coarse graph: the test is about where things run
PLAN = BenchmarkPlan(
    world="tiny", localizer="tiny", methods=("none",), modalities=("dsm",), steps=2, max_eval_samples=4, baseline=False
)


def test_seed_folder_names_the_seed(tmp_path) -> None:
    assert seed_folder(tmp_path, PLAN) == tmp_path  # the preset's own seed: OUT as before
    assert seed_folder(tmp_path, dataclasses.replace(PLAN, world_seed=7)) == tmp_path / "tiny-seed7"


def test_a_seeded_benchmark_runs_in_its_seed_folder_on_the_given_executor(
    tiny_store, tmp_path, copy_store, monkeypatch
) -> None:
    seed = world_seed(tiny_store)
    assert seed is not None  # the simulator records it
    # the world of this seed already simulated where the seeded benchmark looks for it
    copy_store(tiny_store, tmp_path / f"tiny-seed{seed}" / "world")
    pool = ExecutorConfig(kind="local", workers=1)
    seen = []
    real = api.build_graph

    def recording(**kwargs):
        seen.append(kwargs["executor"])
        return real(**kwargs)

    monkeypatch.setattr(api, "build_graph", recording)
    result = run_benchmark(tmp_path, dataclasses.replace(PLAN, world_seed=seed, executor=pool), configs=QUICK)
    assert result.out == tmp_path / f"tiny-seed{seed}" and result.world_seed == seed
    assert seen == [pool]  # the graph's registrations ran where the plan said
    assert f"World `tiny` (seed {seed})" in (result.out / "benchmark.md").read_text()
    assert json.loads((result.out / "benchmark.json").read_text())["provenance"]["world_seed"] == seed
    assert (result.out / "models" / "none-dsm" / "model.pt").is_file() and not (tmp_path / "models").exists()
    # the same store asked for as another seed: refused, nothing filed under the wrong seed
    wrong = tmp_path / f"tiny-seed{seed + 1}"
    wrong.mkdir()
    (wrong / "world").symlink_to(result.out / "world")
    with pytest.raises(GeoalignError, match=f"seed {seed}, not {seed + 1}"):
        run_benchmark(tmp_path, dataclasses.replace(PLAN, world_seed=seed + 1))
    assert not (wrong / "models").exists()


def test_benchmark_command_passes_seed_and_executor(tmp_path, monkeypatch) -> None:
    import geoalign.cli as cli

    plans = []
    monkeypatch.setattr(cli, "_run_benchmark", lambda out, plan, configs: plans.append((out, plan)))
    monkeypatch.setattr(cli, "_print_benchmark", lambda result: None)
    runner = CliRunner()
    args = ["benchmark", "--preset", "tiny", "--out", str(tmp_path), "--seed", "5"]
    result = runner.invoke(cli.app, [*args, "--executor", "ray", "--ray-address", "ray://head:10001"])
    assert result.exit_code == 0, result.output
    out, plan = plans[-1]
    assert plan.world_seed == 5 and plan.executor == ExecutorConfig(kind="ray", ray_address="ray://head:10001")
    assert seed_folder(out, plan) == tmp_path / "tiny-seed5"
    result = runner.invoke(cli.app, args)
    assert result.exit_code == 0 and plans[-1][1].executor == ExecutorConfig()  # local by default
    result = runner.invoke(cli.app, [*args, "--ray-address", "ray://head:10001"])  # without --executor ray
    lines = [ln for ln in result.output.splitlines() if ln.startswith("error:")]
    assert result.exit_code == 2 and len(lines) == 1 and "--executor ray" in lines[0], result.output
