"""The ``geoalign`` command line: parse, load, call the library, save. No algorithm lives here.

Heavy imports (rasterio, embree, torch) happen inside the commands, after argument parsing.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import typer

from geoalign.errors import GeoalignError

app = typer.Typer(
    add_completion=False, no_args_is_help=True, help="Global geo-alignment of vehicle drives and aerial data."
)


def _fail(message: str) -> None:
    from rich.console import Console

    Console(stderr=True).print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code=2)


def friendly_errors(fn: Callable) -> Callable:
    """Turn a GeoalignError (or an unwritable path) into one clear line and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except GeoalignError as exc:
            _fail(str(exc))
        except PermissionError as exc:
            _fail(f"permission denied: {exc.filename or exc}")
        except OSError as exc:  # a full disk, a vanished mount: the system's words and the file
            where = f": {exc.filename}" if exc.filename else ""
            _fail(f"{exc.strerror or exc}{where}")
        except KeyboardInterrupt:
            _fail("interrupted; nothing half-written was left behind")

    return wrapper


@app.command()
@friendly_errors
def simulate(
    out: Path = typer.Option(..., "--out", help="Dataset store to create."),
    preset: str = typer.Option("demo", "--preset", help="tiny, demo or city."),
    seed: int = typer.Option(None, "--seed", help="Override the preset's seed."),
    variant: str = typer.Option(
        "default", "--variant", help="default, or hard: datum shift, seams, sparse DSM, traffic, hills, raw spins."
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing store."),
) -> None:
    """Simulate a synthetic world with exact ground truth into a dataset store."""
    from rich.console import Console

    from geoalign.config import load_sim_preset
    from geoalign.progress import RichProgress
    from geoalign.sim.world import simulate as run_simulation

    cfg = load_sim_preset(preset, seed, variant)
    progress = RichProgress()
    with progress.running():
        summary = run_simulation(cfg, out, progress, overwrite=force)
    Console().print(
        f"[green]wrote[/] {summary.path}: {summary.runs} runs, {summary.length_km:.2f} km, {summary.spins} spins, "
        f"{summary.triangles} triangles, DSM {summary.dsm_shape[1]}x{summary.dsm_shape[0]} px, {summary.dsm_points} DSM points"
    )


@app.command()
@friendly_errors
def info(dataset: Path = typer.Argument(..., help="Dataset store.")) -> None:
    """Runs, kilometres, spins, extent, CRS and split of a dataset store."""
    from rich.console import Console

    from geoalign.io.store import DatasetStore
    from geoalign.summary import dataset_summary, summary_table

    Console().print(summary_table(dataset_summary(DatasetStore.open(dataset))))


@app.command()
@friendly_errors
def show(
    dataset: Path = typer.Argument(..., help="Dataset store."),
    out: Path = typer.Option(..., "--out", help="PNG file to write."),
) -> None:
    """Draw the DSM, the orthophoto, the drives and (with truth) the GNSS error."""
    from geoalign.io.store import DatasetStore
    from geoalign.show import draw_dataset

    draw_dataset(DatasetStore.open(dataset), out)
    typer.echo(f"wrote {out}")


import_app = typer.Typer(no_args_is_help=True, help="Bring real aerial data and drive logs into a dataset store.")
app.add_typer(import_app, name="import")


@import_app.command("aerial")
@friendly_errors
def import_aerial(
    dataset: Path = typer.Argument(..., help="Dataset store (created if it does not exist)."),
    dsm: list[str] = typer.Option(
        ..., "--dsm", help="DSM: LAS/LAZ point tiles or GeoTIFFs; a path or a glob, repeatable."
    ),
    rgb: list[str] = typer.Option([], "--rgb", help="Orthophoto: GeoTIFF, or JPEG/PNG + world file; repeatable."),
    crs: str = typer.Option(None, "--crs", help="The store's CRS (projected, metres); needed for a new store."),
    source_crs: str = typer.Option(
        None, "--source-crs", help="CRS of inputs that carry none (world files, LAS without a CRS record)."
    ),
    resolution: float = typer.Option(0.5, "--resolution", help="DSM cell size, metres."),
    bounds: tuple[float, float, float, float] = typer.Option(
        None, "--bounds", help="xmin ymin xmax ymax in the store CRS."
    ),
    z_unit: str = typer.Option(None, "--z-unit", help="Height unit of inputs without a vertical CRS: m | ft | us-ft."),
    fill_gaps: bool = typer.Option(
        False, "--fill-gaps", help="Fill small holes in a DSM rasterized from points (docs/import.md)."
    ),
    force: bool = typer.Option(False, "--force", help="Replace the store's aerial products."),
) -> None:
    """Aerial products into a store: a DSM from airborne LiDAR or GeoTIFFs, and orthophotos."""
    from rich.console import Console

    from geoalign.ingest.aerial import import_aerial as run_import
    from geoalign.progress import RichProgress

    progress = RichProgress()
    with progress.running():
        done = run_import(
            dataset,
            crs=crs,
            dsm=dsm,
            rgb=rgb,
            source_crs=source_crs,
            resolution=resolution,
            bounds=bounds,
            z_unit=z_unit,
            fill_gaps=fill_gaps,
            force=force,
            progress=progress,
        )
    console = Console()
    for note in done.notes:
        console.print(f"[yellow]note:[/] {note}")
    console.print(f"[green]wrote[/] the aerial products of {done.store} ({done.crs})")


@import_app.command("drive")
@friendly_errors
def import_drive(
    dataset: Path = typer.Argument(..., help="Dataset store (created if it does not exist)."),
    path: Path = typer.Argument(
        ..., help="The drive log: a KITTI raw date or drive folder, an AV2 log folder, a bag, a table folder."
    ),
    fmt: str = typer.Option(..., "--format", help="kitti | av2 | rosbag | table."),
    run: str = typer.Option(None, "--run", help="Run name in the store (default: the log's name)."),
    crs: str = typer.Option(None, "--crs", help="A new store's CRS (default: the UTM zone of the first fix)."),
    lidar_topic: str = typer.Option(None, "--lidar-topic", help="rosbag: the sensor_msgs/PointCloud2 topic."),
    gnss_topic: str = typer.Option(None, "--gnss-topic", help="rosbag: the sensor_msgs/NavSatFix topic."),
    odometry_topic: str = typer.Option(
        None, "--odometry-topic", help="rosbag: the nav_msgs/Odometry topic (absent: LiDAR odometry)."
    ),
    lidar_model: str = typer.Option(
        None,
        "--lidar-model",
        help="The LiDAR, for logs that do not describe it: VLP-16 | VLP-32C | HDL-64E | OS1-64 | Pandar40P.",
    ),
    force: bool = typer.Option(False, "--force", help="Replace a run of the same name."),
) -> None:
    """One drive log into a store as a new run (GNSS, odometry or LiDAR odometry, LiDAR spins)."""
    import dataclasses

    from rich.console import Console

    from geoalign.ingest import read_drive
    from geoalign.ingest.drive_store import write_drive
    from geoalign.ingest.lidar_models import lidar_model as named_lidar
    from geoalign.progress import RichProgress

    log = read_drive(fmt, path, lidar_topic=lidar_topic, gnss_topic=gnss_topic, odometry_topic=odometry_topic)
    if lidar_model is not None:
        log = dataclasses.replace(log, lidar=named_lidar(lidar_model))
    progress = RichProgress()
    with progress.running():
        done = write_drive(dataset, log, run=run, crs=crs, force=force, progress=progress)
    Console().print(
        f"[green]{'created' if done.created_store else 'added to'}[/] {done.store}: run {done.run}, {done.spins} spins, "
        f"{done.gnss_fixes} GNSS fixes, {done.length_m / 1000:.2f} km; odometry from {done.odometry_source}"
        + (f"; {done.dropped_points} points beyond the store's range dropped" if done.dropped_points else "")
    )


EXECUTOR_HELP = "Where the registrations run: local (a process pool over this machine's cores) | ray (docs/scale.md)."
RAY_ADDRESS_HELP = "With --executor ray: join this Ray cluster (e.g. ray://head:10001); default: start a local Ray."
CONFIG_HELP = "A stage config file (YAML, sections graph / vehicle_to_map / map_to_vehicle / localizer; geoalign/presets/stages.yaml)."


@app.command()
@friendly_errors
def graph(
    dataset: Path = typer.Argument(..., help="Dataset store."),
    force: bool = typer.Option(False, "--force", help="Rebuild even if a current graph exists."),
    node_every: int = typer.Option(
        None, "--node-every", help="One pose node per this many spins (default: the config's, 1)."
    ),
    no_loops: bool = typer.Option(False, "--no-loops", help="GNSS + odometry only."),
    config: Path = typer.Option(None, "--config", help=CONFIG_HELP),
    executor: str = typer.Option("local", "--executor", help=EXECUTOR_HELP),
    ray_address: str = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
) -> None:
    """Build the self-consistent factor graph of every drive (GNSS + odometry + loop closures)."""
    import dataclasses

    from geoalign import api
    from geoalign.configs import read_config_file
    from geoalign.parallel import ExecutorConfig

    where = ExecutorConfig(kind=executor, ray_address=ray_address)

    cfg = read_config_file(config).graph
    if node_every is not None:
        cfg = dataclasses.replace(cfg, node_every=node_every)
    if no_loops:
        cfg = dataclasses.replace(cfg, loops=dataclasses.replace(cfg.loops, enabled=False))
    _run_stage(
        "self-consistent graph",
        lambda p: api.build_graph(store=dataset, config=cfg, progress=p, force=force, executor=where),
    )


@app.command()
@friendly_errors
def align(
    dataset: Path = typer.Argument(..., help="Dataset store with a self-consistent graph."),
    method: str = typer.Option("vehicle-to-map", "--method", help="vehicle-to-map | map-to-vehicle."),
    force: bool = typer.Option(False, "--force", help="Recompute even if current."),
    every: int = typer.Option(
        None, "--every", help="vehicle-to-map: register every n-th graph node against the DSM (default 10)."
    ),
    unaries: str = typer.Option(
        None,
        "--unaries",
        help="vehicle-to-map: field (measurements of the map's correction field where the "
        "features are; default) | pose (the reference's pose prior at the node).",
    ),
    tile: float = typer.Option(None, "--tile", help="map-to-vehicle: tile size in metres (default 32)."),
    config: Path = typer.Option(None, "--config", help=CONFIG_HELP),
    executor: str = typer.Option("local", "--executor", help=EXECUTOR_HELP),
    ray_address: str = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
) -> None:
    """Align the vehicle data and the aerial map."""
    import dataclasses

    from geoalign import api
    from geoalign.configs import read_config_file
    from geoalign.parallel import ExecutorConfig

    where = ExecutorConfig(kind=executor, ray_address=ray_address)

    configs = read_config_file(config)
    stage_cfg = configs.for_method(method)
    options: dict[str, dict[str, Any]] = {
        "vehicle-to-map": {"every": every, "unaries": unaries},
        "map-to-vehicle": {"tile_m": tile},
    }
    flags = {"every": "--every", "unaries": "--unaries", "tile_m": "--tile"}
    other = [flags[k] for m, opts in options.items() if m != method for k, v in opts.items() if v is not None]
    if other:
        raise GeoalignError(f"{', '.join(other)} do(es) not apply to --method {method}")
    given = {k: v for k, v in options[method].items() if v is not None}
    stage_cfg = dataclasses.replace(stage_cfg, **given)
    _run_stage(
        f"{method} alignment",
        lambda p: api.align(
            store=dataset,
            method=method,
            graph_config=configs.graph,
            config=stage_cfg,
            progress=p,
            force=force,
            executor=where,
        ),
    )


@app.command()
@friendly_errors
def train(
    dataset: Path = typer.Argument(..., help="Dataset store."),
    labels: str = typer.Option(
        "vehicle-to-map", "--labels", help="none | map-to-vehicle | vehicle-to-map | truth | world | a poses.parquet."
    ),
    modality: str = typer.Option("dsm", "--modality", help="rgb | dsm | rgb+dsm."),
    out: Path = typer.Option(None, "--out", help="Model folder (default models/<labels>-<modality>)."),
    steps: int = typer.Option(None, "--steps", help="Training steps (default from the preset)."),
    preset: str = typer.Option("demo", "--preset", help="Localizer preset: tiny | demo | city."),
    device: str = typer.Option(None, "--device", help="cpu or cuda (default: cuda if available)."),
    force: bool = typer.Option(False, "--force", help="Retrain even if a finished model exists."),
    yaw: str = typer.Option(
        None,
        "--yaw",
        help="Yaw candidates by 'rotated' templates or the 'polar' representation (default from the preset).",
    ),
    config: Path = typer.Option(None, "--config", help=CONFIG_HELP + " Its localizer section overrides the preset."),
    executor: str = typer.Option(
        "local", "--executor", help="Where the online rasters are built: local (a process pool) | ray (docs/scale.md)."
    ),
    ray_address: str = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
) -> None:
    """Train the learned localizer on a label source and aerial modality (resumes if interrupted)."""
    from geoalign import api
    from geoalign.configs import read_config_file
    from geoalign.parallel import ExecutorConfig
    from geoalign.progress import RichProgress

    cfg = api.localizer_config(preset=preset, overrides=read_config_file(config).localizer, steps=steps, yaw=yaw)
    progress = RichProgress()
    with progress.running():
        result = api.train_localizer(
            store=dataset,
            labels=labels,
            modality=modality,
            out=out,
            config=cfg,
            device=device,
            force=force,
            progress=progress,
            executor=ExecutorConfig(kind=executor, ray_address=ray_address),
        )
    typer.echo(f"wrote {result.model_path} ({result.steps} steps, {result.seconds:.0f} s)")


@app.command()
@friendly_errors
def evaluate(
    dataset: Path = typer.Argument(..., help="Dataset store."),
    model: str = typer.Option(..., "--model", help="A model folder, or 'baseline' (NCC, no learning)."),
    labels: str = typer.Option("vehicle-to-map", "--labels", help="Label source of the priors (as for train)."),
    modality: str = typer.Option(None, "--modality", help="Needed for the baseline; a model knows its own."),
    preset: str = typer.Option(
        "demo", "--preset", help="The baseline's sample geometry: localizer preset tiny | demo | city."
    ),
    max_samples: int = typer.Option(None, "--max-samples"),
) -> None:
    """RMS / P50 / P99 lateral, longitudinal, yaw error on the held-out region, vs map-frame truth."""
    from geoalign import api
    from geoalign.evaluate.metrics import markdown_table
    from geoalign.progress import RichProgress

    progress = RichProgress()
    with progress.running():
        result = api.evaluate_localizer(
            store=dataset,
            model=model,
            labels=labels,
            modality=modality,
            preset=preset,
            max_samples=max_samples,
            progress=progress,
        )
    typer.echo(markdown_table({str(model): result.metrics}))


@app.command()
@friendly_errors
def localize(
    dataset: Path = typer.Argument(..., help="Dataset store."),
    model: str = typer.Option(..., "--model", help="A model folder, or 'baseline'."),
    run: str = typer.Option(..., "--run"),
    spin: int = typer.Option(..., "--spin"),
    labels: str = typer.Option("vehicle-to-map", "--labels"),
    modality: str = typer.Option(None, "--modality", help="Needed for the baseline; a model knows its own."),
    offset: tuple[float, float, float] = typer.Option((0.5, -0.4, 1.5), "--offset", help="Prior offset: m, m, deg."),
    figure: Path = typer.Option(None, "--figure", help="Write the Fig. 5-style picture here."),
    preset: str = typer.Option(
        "demo", "--preset", help="The baseline's sample geometry: localizer preset tiny | demo | city."
    ),
) -> None:
    """Localize one spin window from a perturbed prior: x, y, theta and their sigmas."""
    from geoalign import api

    shot = api.localize_spin(
        store=dataset,
        model=model,
        run=run,
        spin=spin,
        labels=labels,
        modality=modality,
        offset=offset,
        figure=figure,
        preset=preset,
    )
    est = shot.estimate
    typer.echo(
        f"estimate in the prior frame: x {est[0]:+.3f} m, y {est[1]:+.3f} m, theta {np.degrees(est[2]):+.3f} deg "
        f"(sigma {est[3]:.3f} m, {est[4]:.3f} m, {np.degrees(est[5]):.3f} deg)"
    )
    if figure is not None:
        typer.echo(f"wrote {figure}")


@app.command()
@friendly_errors
def track(
    dataset: Path = typer.Argument(..., help="Dataset store."),
    model: str = typer.Option(..., "--model", help="A model folder, or 'baseline' (with --modality)."),
    run: str = typer.Option(..., "--run", help="The run to track."),
    labels: str = typer.Option(
        "vehicle-to-map", "--labels", help="Label source: the start pose, the aerial map and the truth frame."
    ),
    start_offset: tuple[float, float, float] = typer.Option(
        (0.0, 0.0, 0.0), "--start-offset", help="Cold-start prior: the first label pose moved by m, m, deg."
    ),
    out: Path = typer.Option(None, "--out", help="Output folder (default reports/track-<run>-<model>)."),
    sigma: str = typer.Option(
        "calibrated", "--sigma", help="'calibrated' (the model's calibration.json, made if missing) or 'raw'."
    ),
    modality: str = typer.Option(None, "--modality", help="Needed for the baseline; a model knows its own."),
    preset: str = typer.Option("demo", "--preset", help="The baseline's geometry: localizer preset."),
    correlated_errors: bool = typer.Option(
        False,
        "--correlated-errors",
        help="Model the matcher's errors that persist from window to window (a bias state; docs/tracking.md).",
    ),
) -> None:
    """Track a run window by window: the localizer fused with the odometry (docs/tracking.md)."""
    from geoalign import api
    from geoalign.progress import RichProgress
    from geoalign.track.config import TrackerConfig

    progress = RichProgress()
    with progress.running():
        result = api.track_run(
            store=dataset,
            model=model,
            run=run,
            labels=labels,
            start_offset=start_offset,
            out=out,
            sigma=sigma,
            config=TrackerConfig(correlated_errors=correlated_errors),
            modality=modality,
            preset=preset,
            progress=progress,
        )
    r = result.report
    if "rms_lateral_m" in r and r["rms_lateral_m"] is not None:
        typer.echo(
            f"RMS lat {r['rms_lateral_m']:.3f} m, lon {r['rms_longitudinal_m']:.3f} m, yaw {r['rms_yaw_deg']:.3f} deg; "
            f"P99 lat {r['p99_lateral_m']:.3f} m, lon {r['p99_longitudinal_m']:.3f} m, yaw {r['p99_yaw_deg']:.3f} deg"
        )
        held = r.get("nees_filtered_held_out")
        on_held = f"; held-out frames {held:.2f}" if held is not None else ""
        typer.echo(f"NEES filtered {r['nees_filtered']:.2f}, raw {r['nees_raw']:.2f} (dof 3){on_held}")
    typer.echo(f"{r['frames']} frames, lost {100 * r['lost_fraction']:.1f}%, {r['losses']} losses, {r['hz']:.1f} Hz")
    typer.echo(f"wrote {result.out_dir}")


@app.command()
@friendly_errors
def register(
    source: Path = typer.Argument(..., help="Point cloud to correct: LAS/LAZ/PLY/PCD, georeferenced."),
    to: Path = typer.Option(..., "--to", help="Aerial data: a DSM GeoTIFF or airborne points (LAS/LAZ/PLY/PCD)."),
    source_crs: str = typer.Option(None, "--source-crs", help="CRS of every input that carries none."),
    init: tuple[float, float, float] = typer.Option(
        (0.0, 0.0, 0.0), "--init", help="Starting guess of the correction: DX DY (m) DYAW (deg), about the centroid."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of the table."),
) -> None:
    """Register a point cloud to aerial data: the correction to apply to SOURCE, its sigmas and the
    verdict (docs/register.md)."""
    import json

    from rich.console import Console

    from geoalign.registration.cross_modal import register_cloud

    res = register_cloud(source, to, source_crs=source_crs, init=init)
    if as_json:
        print(json.dumps(res.as_json()))
        return
    console = Console()
    for note in res.notes:
        console.print(f"[yellow]note:[/] {note}", highlight=False)
    verdict = "[green]accepted[/]" if res.accepted else f"[red]rejected[/]: {res.reason}"
    console.print(
        f"correction dx {res.dx_m:+.3f} m  dy {res.dy_m:+.3f} m  dz {res.dz_m:+.3f} m  dyaw {res.dyaw_deg:+.3f}°\n"
        f"sigma      x {res.sigma_x_m:.3f} m  y {res.sigma_y_m:.3f} m  yaw {res.sigma_yaw_deg:.3f}°\n"
        f"target {res.target_form} in {res.work_crs}, voxel {res.voxel_m:.2f} m, start {res.start}: {verdict}",
        highlight=False,
    )


def _run_stage(title: str, run: Callable) -> None:
    """Run ``run(progress)`` (a stage: returns its ``StageOutcome``) under a progress bar, then print
    its report and where it went."""
    from rich.console import Console

    from geoalign.progress import RichProgress

    progress = RichProgress()
    with progress.running():
        outcome = run(progress)
    report, out = outcome.report, outcome.out
    console = Console()
    if outcome.reused:
        console.print(
            f"[yellow]current:[/] {out} was made from the same inputs; its report (use --force to recompute):"
        )
    console.print(_report_table(title, report))
    for key, rows in report.items():
        if isinstance(rows, list) and rows and isinstance(rows[0], dict):
            console.print(_rows_table(key.replace("_", " "), rows))
    if not outcome.reused:
        console.print(f"[green]wrote[/] {out}")


def _cell(v) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def _report_table(title: str, report: dict):
    """The scalar entries of a stage report, one per row."""
    from rich.table import Table

    t = Table(title=title, show_header=False, title_justify="left")
    for k, v in report.items():
        if not isinstance(v, (dict, list)):
            t.add_row(k, _cell(v))
    return t


def _rows_table(title: str, rows: list[dict]):
    """A list of same-keyed records (e.g. a parameter sweep) as a table."""
    from rich.table import Table

    t = Table(title=title, title_justify="left")
    for k in rows[0]:
        t.add_column(k.replace("_", " "), justify="right")
    for r in rows:
        t.add_row(*(_cell(r.get(k)) for k in rows[0]))
    return t


@app.command()
@friendly_errors
def benchmark(
    preset: str = typer.Option("demo", "--preset", help="World preset: tiny | demo | city."),
    out: Path = typer.Option(..., "--out", help="Benchmark folder (the world is simulated into OUT/world, or reused)."),
    localizer: str = typer.Option(
        None, "--localizer", help="Localizer preset (default: the world's; city on CPU: demo)."
    ),
    methods: str = typer.Option(
        "none,map-to-vehicle,vehicle-to-map", "--methods", help="Label sources, comma-separated."
    ),
    modalities: str = typer.Option("rgb,dsm,rgb+dsm", "--modalities", help="Aerial modalities, comma-separated."),
    steps: int = typer.Option(None, "--steps", help="Training steps per model (default: the localizer preset's)."),
    max_samples: int = typer.Option(None, "--max-samples", help="Held-out samples per evaluation (default: all)."),
    jobs: int = typer.Option(
        None, "--jobs", help="Models trained side by side (default: 2 on >= 2 CPUs without a GPU)."
    ),
    config: Path = typer.Option(None, "--config", help=CONFIG_HELP),
    track: bool = typer.Option(False, "--track", help="Also track every run with each model (tracked rows)."),
    seed: int = typer.Option(
        None,
        "--seed",
        help="The world's simulator seed (default: the preset's); the benchmark then goes into OUT/<preset>-seed<N>/.",
    ),
    executor: str = typer.Option("local", "--executor", help=EXECUTOR_HELP),
    ray_address: str = typer.Option(None, "--ray-address", help=RAY_ADDRESS_HELP),
) -> None:
    """The ablation: {none, map-to-vehicle, vehicle-to-map} x {rgb, dsm, rgb+dsm}, resumable (docs/benchmark.md)."""
    from geoalign.configs import read_config_file
    from geoalign.evaluate.benchmark_plan import BenchmarkPlan, default_jobs, default_localizer
    from geoalign.parallel import ExecutorConfig

    where = ExecutorConfig(kind=executor, ray_address=ray_address)
    configs = read_config_file(config)
    plan = BenchmarkPlan(
        preset,
        localizer or default_localizer(preset),
        _names(methods),
        _names(modalities),
        steps,
        max_samples,
        world_seed=seed,
        jobs=jobs or default_jobs(),
        localizer_overrides=configs.localizer,
        track=track,
        executor=where,
    )
    _print_benchmark(_run_benchmark(out, plan, configs))


@app.command()
@friendly_errors
def demo(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Working directory of the demo."),
    preset: str = typer.Option("demo", "--preset", help="World preset (tiny for a quick look)."),
) -> None:
    """The README demo: simulate the world (reused if present), build the self-consistent graph, align
    both ways, train a no-alignment and a vehicle-to-map DSM + imagery localizer, evaluate them."""
    from geoalign.configs import StageConfigs
    from geoalign.evaluate.benchmark_plan import BenchmarkPlan, default_jobs, default_localizer
    from geoalign.io.store import DatasetStore
    from geoalign.show import draw_dataset

    plan = BenchmarkPlan(
        preset, default_localizer(preset), ("none", "vehicle-to-map"), ("rgb+dsm",), baseline=True, jobs=default_jobs()
    )
    result = _run_benchmark(out, plan, StageConfigs(), also_align=("map-to-vehicle",))
    draw_dataset(DatasetStore.open(result.out / "world"), result.out / "world.png")
    _print_benchmark(result)


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def _run_benchmark(out: Path, plan, configs, also_align: tuple[str, ...] = ()):
    from geoalign.evaluate.benchmark import run_benchmark
    from geoalign.progress import RichProgress

    progress = RichProgress()
    with progress.running():
        return run_benchmark(out, plan, configs=configs, progress=progress, also_align=also_align)


def _print_benchmark(result) -> None:
    from rich.console import Console
    from rich.table import Table

    from geoalign.evaluate.benchmark_report import console_table

    console = Console()
    console.print(console_table(result))
    align = Table(title="label error of each alignment vs truth", title_justify="left")
    for name in ("label source", "RMS (m)", "RMS (°)"):
        align.add_column(name)
    for name, e in result.alignment.items():
        align.add_row(name, f"{e['rms_m']:.3f}", f"{e['rms_deg']:.3f}")
    console.print(align)
    console.print(f"took {result.seconds.get('total', 0):.0f} s")
    console.print(f"[green]report:[/] {result.out / 'benchmark.md'} (+ .csv, .json)")
    console.print(
        f"[green]figures:[/] {result.out / 'figures'}/, {result.out / 'world.png' if (result.out / 'world.png').exists() else ''} "
        f"and each stage's under {result.out / 'world' / 'graphs'}/ and {result.out / 'world' / 'aligned'}/"
    )


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
