"""What a benchmark run is asked to do and what it returns: the plan, one model's outcome, the result."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geoalign.errors import GeoalignError
from geoalign.parallel import ExecutorConfig

METHODS = ("none", "map-to-vehicle", "vehicle-to-map")
MODALITIES = ("rgb", "dsm", "rgb+dsm")
BASELINE = "ncc-baseline"


@dataclass(frozen=True)
class BenchmarkPlan:
    world: str = "demo"  # simulator preset of the world (reused if the store exists)
    localizer: str = "demo"  # localizer preset (city: the reference's 0.2 m grid, GPU)
    methods: tuple[str, ...] = METHODS
    modalities: tuple[str, ...] = MODALITIES
    steps: int | None = None  # training steps (default: the localizer preset's)
    max_eval_samples: int | None = None
    baseline: bool = True
    seed: int = 0
    device: str | None = None
    jobs: int = 1  # models trained side by side, one process or Ray task each (one torch thread each on CPU)
    localizer_overrides: dict[str, Any] = field(default_factory=dict)  # over the localizer preset (--config)
    track: bool = False  # also track every run with each learned model (geoalign.track; tracked rows)
    world_seed: int | None = None  # the simulator's seed (None: the preset's); see seed_folder
    # where the graph's and the alignments' registrations run, and the models (``jobs`` at a time)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)

    def __post_init__(self) -> None:
        bad = [m for m in self.methods if m not in METHODS] + [m for m in self.modalities if m not in MODALITIES]
        if bad:
            raise GeoalignError(
                f"unknown method/modality {', '.join(bad)}; methods: {', '.join(METHODS)}; "
                f"modalities: {', '.join(MODALITIES)}"
            )
        if not self.methods or not self.modalities:
            raise GeoalignError("a benchmark needs at least one method and one modality")
        if self.jobs < 1:
            raise GeoalignError(f"jobs must be >= 1, got {self.jobs}")

    def models(self) -> list[tuple[str, str]]:
        return [(m, mod) for m in self.methods for mod in self.modalities]


def default_localizer(world: str) -> str:
    """The localizer preset for a world preset: its namesake, but ``city`` (0.2 m, 20k steps) only
    on a GPU; on CPU the ``demo`` localizer (0.4 m grid) keeps the city benchmark to hours."""
    if world == "city":
        import torch

        return "city" if torch.cuda.is_available() else "demo"
    return world if world in ("tiny", "demo") else "demo"


def default_jobs() -> int:
    """Two models side by side on a multi-core CPU machine (each trains on one thread: measured
    faster than one model on two threads, docs/localizer.md); one at a time on a GPU."""
    import os

    import torch

    return 1 if torch.cuda.is_available() else max(1, min(2, os.cpu_count() or 1))


def seed_folder(out: str | Path, plan: BenchmarkPlan) -> Path:
    """The benchmark folder of a plan: ``out`` itself for the preset's own seed, else
    ``out/<world>-seed<N>`` (the world, its models and tables together, as bench_seeds names
    its stores), so that benchmarks of two seeds never share a folder."""
    out = Path(out)
    return out if plan.world_seed is None else out / f"{plan.world}-seed{plan.world_seed}"


def model_name(method: str, modality: str) -> str:
    return f"{method}-{modality.replace('+', '_')}"


@dataclass
class ModelOutcome:
    method: str
    modality: str
    metrics: dict[str, Any]
    info: dict[str, Any]
    train_seconds: float | None
    errors_path: Path
    seconds: float = 0.0  # wall time of this model's training and evaluation in this call


@dataclass
class BenchmarkResult:
    out: Path
    plan: BenchmarkPlan
    alignment: dict[str, dict[str, float]]  # label source -> its error against truth
    models: list[ModelOutcome] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    tracks: list[ModelOutcome] = field(default_factory=list)  # tracked rows (plan.track), held-out frames
    world_seed: int | None = None  # the seed the world was simulated with (None: unknown)
