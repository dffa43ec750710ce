"""The executors (geoalign/parallel/): the graph and vehicle-to-map stages on a local Ray cluster
(num_cpus=2) give the same decisions and bit-identical poses as the local process pool, with
single-threaded registrations; the localizer's online rasters are the same wherever they are
built; a worker killed mid-stage costs nothing but time; an interrupted stage resumes from its
checkpoint to the same answer."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from geoalign.align.vehicle_to_map import VehicleToMapConfig, register_all
from geoalign.align.vehicle_to_map_stage import align_vehicle_to_map, registrations_checkpoint
from geoalign.errors import GeoalignError
from geoalign.evaluate.truth.labels import truth_labels
from geoalign.graph.build import build_self_consistent_graph
from geoalign.graph.config import GraphConfig
from geoalign.graph.stage import load_self_consistent, run_graph_stage
from geoalign.io.checkpoint import Checkpoint
from geoalign.localize.config import localizer_preset
from geoalign.localize.samples import build_sample_set
from geoalign.parallel import Executor, ExecutorConfig, open_executor, run_ordered
from geoalign.parallel.executor import chunks
from geoalign.parallel.ray_executor import RayExecutor
from geoalign.progress import NullProgress

ray = pytest.importorskip("ray")

GRAPH = dataclasses.replace(
    GraphConfig(node_every=2),
    loops=dataclasses.replace(
        GraphConfig().loops,
        candidate_every_m=24.0,  # a third of the default candidates: the test's time
        registration=dataclasses.replace(GraphConfig().loops.registration, num_threads=1),
    ),
)
V2M = VehicleToMapConfig(every=40, registration=dataclasses.replace(VehicleToMapConfig().registration, num_threads=1))


@pytest.fixture(scope="module")
def ray_executor():
    """One local Ray for the module (its start takes seconds)."""
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    ray.cloudpickle.register_pickle_by_value(__import__(__name__))  # the killing task below
    try:
        yield RayExecutor()
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def store(tiny_store, tmp_path_factory, copy_store):
    return copy_store(tiny_store, tmp_path_factory.mktemp("parallel") / "world")


@pytest.fixture(scope="module")
def graphs(store, ray_executor):
    """The graph stage on Ray (written into the store) and the same graph on the local pool."""
    on_ray = run_graph_stage(store, GRAPH, NullProgress(), executor=ray_executor)
    local = build_self_consistent_graph(store, GRAPH, executor=ExecutorConfig(workers=2))
    return on_ray, local


def test_graph_on_ray_equals_the_local_pool(store, graphs):
    on_ray, local = graphs
    sc = load_self_consistent(store, GRAPH)
    accepted_local = {lc.key for i, lc in enumerate(local.loops) if lc.accepted and i not in set(local.pruned)}
    assert {lc.key for lc in sc.loops} == accepted_local
    assert len(accepted_local) >= 10
    assert on_ray.report["loop_closures_accepted"] == len(accepted_local)
    for tr, T in zip(sc.poses, local.T):
        # poses.parquet holds float64 poses as quaternions: equal to rounding
        assert np.abs(tr.T - T).max() < 1e-9


@pytest.fixture(scope="module")
def reference(store, graphs):
    """Vehicle-to-map's registrations on the local pool (2 workers, one thread each)."""
    return register_all(store, load_self_consistent(store, GRAPH), V2M, executor=ExecutorConfig(workers=2))


def test_vehicle_to_map_on_ray_is_bit_identical_to_the_local_pool(store, graphs, ray_executor):
    # the whole stage's computation (coarse start, registrations, degenerate reruns, the solve)
    with_ray = align_vehicle_to_map(store, GRAPH, V2M, NullProgress(), executor=ray_executor)
    local = align_vehicle_to_map(store, GRAPH, V2M, NullProgress(), executor=ExecutorConfig(workers=2))
    assert [u.accepted for u in with_ray.first_pass] == [u.accepted for u in local.first_pass]
    assert [u.range_m for u in with_ray.first_pass] == [u.range_m for u in local.first_pass]  # the ladder's
    assert np.array_equal([u.T_map_vehicle for u in with_ray.first_pass], [u.T_map_vehicle for u in local.first_pass])
    assert sum(u.accepted for u in local.first_pass) >= 0.7 * len(local.first_pass)
    assert with_ray.again == local.again and with_ray.pruned == local.pruned
    for a, b in zip(with_ray.poses, local.poses):
        assert np.array_equal(a, b)


def _dies_once(marker: str, item: int) -> None:
    """Kill this worker process the first time item 3 runs (the marker file says it happened)."""
    if item == 3 and not os.path.exists(marker):
        Path(marker).touch()
        os._exit(1)


class KillingExecutor(Executor):
    """An executor whose worker dies the first time it runs item 3 of a stage."""

    def __init__(self, inner: Executor, marker: Path) -> None:
        self.inner, self.marker, self.workers = inner, str(marker), inner.workers

    def share(self, value):
        return self.inner.share((self.marker, value))

    def imap(self, fn, shared, items):
        return self.inner.imap(_killing_task, self.inner.share((fn, shared)), list(enumerate(items)))


def _killing_task(shared, numbered):
    fn, inner_shared = shared.get()
    i, item = numbered
    marker, _ = inner_shared.get()
    _dies_once(marker, i)
    return fn(_Unwrapped(inner_shared), item)


class _Unwrapped:
    """The stage's own shared input behind the (marker, value) pair."""

    def __init__(self, shared) -> None:
        self.shared = shared

    def get(self):
        return self.shared.get()[1]

    def derived(self, name, build):
        return self.shared.derived(name, build)


@pytest.mark.parametrize("kind", ["ray", "local"])
def test_a_worker_killed_mid_stage_changes_nothing(store, graphs, reference, ray_executor, tmp_path, kind):
    inner = ray_executor if kind == "ray" else open_executor(ExecutorConfig(workers=2))
    marker = tmp_path / "killed"
    try:
        results = register_all(store, load_self_consistent(store, GRAPH), V2M, executor=KillingExecutor(inner, marker))
    finally:
        if kind == "local":
            inner.close()
    assert marker.exists()  # a worker did die
    assert np.array_equal([u.T_map_vehicle for u in results], [u.T_map_vehicle for u in reference])
    assert [u.accepted for u in results] == [u.accepted for u in reference]


def test_an_interrupted_stage_on_ray_resumes_to_the_same_answer(store, graphs, reference, ray_executor, tmp_path):
    sc = load_self_consistent(store, GRAPH)

    def checkpoint() -> Checkpoint:  # the stage's own, flushed every 4 registrations instead of 25
        real = registrations_checkpoint(tmp_path / "work", {"test": "resume"})
        return Checkpoint(
            real.work, real.inputs, to_columns=real.to_columns, from_columns=real.from_columns, key=real.key, every=4
        )

    first, seen = checkpoint(), []

    def record_then_stop(u):
        first.record(u)
        seen.append(u)
        if len(seen) == 10:
            raise KeyboardInterrupt  # Ctrl-C after 10 registrations: 8 were flushed

    with pytest.raises(KeyboardInterrupt):
        register_all(store, sc, V2M, on_result=record_then_stop, executor=ray_executor)
    done = checkpoint().load()
    assert len(done) == 8 and len(reference) > 10
    computed = []
    resumed = register_all(store, sc, V2M, done=done, on_result=computed.append, executor=ray_executor)
    assert len(computed) == len(reference) - 8
    assert [u.accepted for u in resumed] == [u.accepted for u in reference]
    fresh = {(u.run, u.node) for u in computed}
    for u, v in zip(resumed, reference):
        if (u.run, u.node) in fresh:  # registered after the resume: bit-identical
            assert np.array_equal(u.T_map_vehicle, v.T_map_vehicle)
        else:  # read back from the checkpoint, which stores a pose as a quaternion: equal to rounding
            assert np.abs(u.T_map_vehicle - v.T_map_vehicle).max() < 1e-9


def _fails(shared, item):
    if item == 2:
        raise GeoalignError("item 2 is bad")
    return item


@pytest.mark.parametrize("kind", ["ray", "local", "in-process"])
def test_results_come_in_item_order_and_a_task_error_is_itself(ray_executor, kind):
    ex = {"ray": ray_executor, "local": None, "in-process": None}[kind]
    ex = ex or open_executor(ExecutorConfig(workers=2 if kind == "local" else 1))
    try:
        shared = ex.share(None)
        assert run_ordered(ex, _square, shared, list(range(7))) == [i * i for i in range(7)]
        with pytest.raises(GeoalignError, match="item 2 is bad"):
            run_ordered(ex, _fails, shared, list(range(5)))
    finally:
        if kind != "ray":
            ex.close()


def _square(shared, item):
    return item * item


def test_online_rasters_on_ray_and_the_pool_equal_those_built_in_process(store, ray_executor, tmp_path):
    labels, cfg = truth_labels(store, "dsm"), localizer_preset("tiny", sample_stride=10)
    here = build_sample_set(store, labels, "dsm", cfg, "train")
    assert len(here.index) > 40 and here.usable.any()  # several chunks per worker
    with open_executor(ExecutorConfig(workers=2)) as pool:
        on_pool = build_sample_set(store, labels, "dsm", cfg, "train", tmp_path / "cache", executor=pool)
    on_ray = build_sample_set(store, labels, "dsm", cfg, "train", executor=ray_executor)
    for other in (on_pool, on_ray):
        assert np.array_equal(other.index.spin, here.index.spin)
        assert np.array_equal(other.usable, here.usable)
        assert np.array_equal(np.asarray(other.online), np.asarray(here.online))
    assert isinstance(on_pool.online, np.memmap) and not list((tmp_path / "cache").glob("*partial*"))


def test_chunks_cover_the_items_in_order_within_their_bounds():
    items = list(range(100))
    for workers, least in [(1, 1), (1, 8), (2, 1), (2, 8), (8, 1), (64, 3)]:
        cut = chunks(items, workers, most=16, least=least)
        assert [x for c in cut for x in c] == items
        assert all(least <= len(c) <= max(16, least) for c in cut[:-1])
    assert len(chunks(items, 1)) == 100  # in this process: each result on its own
    assert len(chunks(items, 1, least=8)) == 13
    assert len(chunks(items, 2)) == 8  # about four per worker
    assert chunks([], 2) == []


def test_executor_choice_is_checked():
    with pytest.raises(GeoalignError, match="executor must be one of"):
        ExecutorConfig(kind="dask")
    with pytest.raises(GeoalignError, match="needs --executor ray"):
        ExecutorConfig(ray_address="ray://head:10001")
