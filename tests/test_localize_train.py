"""Samples, training, resume and evaluation on the tiny simulated store."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from geoalign.errors import GeoalignError
from geoalign.evaluate.localizer import evaluate
from geoalign.evaluate.truth.labels import truth_labels, world_truth_labels
from geoalign.io.spins import Spin, SpinReader
from geoalign.io.tables import poses_to_columns, write_table
from geoalign.localize import se2
from geoalign.localize.baseline import NCCBaseline
from geoalign.localize.config import localizer_preset
from geoalign.localize.infer import load_localizer, localization_figure
from geoalign.localize.labels import labels_from_poses_parquet
from geoalign.localize.matching import localization_loss
from geoalign.localize.model import Localizer
from geoalign.localize.online import OnlineRasterBuilder
from geoalign.localize.samples import (
    MIRROR,
    TURN,
    LocalizerDataset,
    batch_keys,
    build_sample_set,
    fixed_keys,
)
from geoalign.localize.train import train


@pytest.fixture(scope="module")
def cfg():
    return localizer_preset("tiny", sample_stride=25)


@pytest.fixture(scope="module")
def labels(tiny_store):
    return truth_labels(tiny_store, "rgb+dsm")


@pytest.fixture(scope="module")
def train_set(tiny_store, labels, cfg):
    return build_sample_set(tiny_store, labels, "rgb+dsm", cfg, "train")


def test_samples_respect_the_split_and_the_target(tiny_store, labels, cfg, train_set) -> None:
    assert len(train_set.index) > 10 and train_set.usable.all()
    assert tiny_store.in_train_region(train_set.index.pose[:, :2, 3]).all()
    ev = build_sample_set(tiny_store, labels, "rgb+dsm", cfg, "eval")
    assert tiny_store.in_eval_region(ev.index.pose[:, :2, 3]).all()
    occupancy = np.asarray(train_set.online[:, 3], dtype=np.float32).mean()
    assert 0.05 < occupancy < 0.9  # a real LiDAR raster: neither empty nor full
    ds = LocalizerDataset(train_set, labels, "rgb+dsm", cfg)
    key = np.array([3, 0.4, -0.7, math.radians(2.0)])
    item = ds[key]
    assert item["online"].shape == (4, cfg.raster_px, cfg.raster_px)
    assert item["aerial"].shape == (4, cfg.patch_px, cfg.patch_px)
    prior, target = ds.prior(key)
    label = se2.from_se3(train_set.index.pose[3])
    # the target is the vehicle in the prior frame: prior ∘ target = label
    assert np.allclose(se2.compose(prior, target), label, atol=1e-9)
    assert np.allclose(item["target"].numpy(), se2.inverse(key[1:]), atol=1e-6)


@pytest.mark.parametrize("yaw_representation", ["rotated", "polar"])
def test_a_few_steps_lower_the_loss(train_set, labels, cfg, yaw_representation: str) -> None:
    torch.manual_seed(0)
    ds = LocalizerDataset(train_set, labels, "rgb+dsm", cfg)
    batch = [ds[k] for k in fixed_keys(train_set.pool(), 4, cfg, seed=1)]
    b = {k: torch.stack([x[k] for x in batch]) for k in batch[0]}
    model = Localizer(dataclasses.replace(cfg, yaw_representation=yaw_representation), "rgb+dsm")
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def loss() -> torch.Tensor:
        out = model(b["online"], b["aerial"])
        return localization_loss(out["mu"], out["sigma"], b["target"], b["sigma"], cfg.alpha_xy, cfg.alpha_yaw)

    with torch.no_grad():
        first = float(loss())
    for _ in range(12):
        opt.zero_grad()
        value = loss()
        value.backward()
        opt.step()
    with torch.no_grad():
        assert float(loss()) < 0.8 * first


def test_resume_gives_the_same_next_step_loss(tiny_store, tmp_path) -> None:
    cfg = localizer_preset("tiny", sample_stride=25, steps=4, checkpoint_every=1, val_every=2)
    labels = truth_labels(tiny_store, "dsm")
    full = train(tiny_store, labels, "dsm", cfg, tmp_path / "full")
    assert len(full.losses) == 4 and full.model_path.is_file() and len(full.validation) == 2
    part = train(tiny_store, labels, "dsm", cfg, tmp_path / "part", stop_at=2)
    assert part.steps == 2 and not part.model_path.is_file()
    rest = train(tiny_store, labels, "dsm", cfg, tmp_path / "part")
    assert rest.resumed_from == 2 and rest.steps == 4
    assert rest.losses[:2] == part.losses[:2]
    assert rest.losses[2] == pytest.approx(full.losses[2], rel=1e-6, abs=1e-6)
    assert rest.losses[3] == pytest.approx(full.losses[3], rel=1e-5, abs=1e-5)
    again = train(tiny_store, labels, "dsm", cfg, tmp_path / "part")  # finished: nothing to do
    assert again.steps == 4 and again.seconds == 0.0
    with pytest.raises(GeoalignError, match="another config"):
        train(tiny_store, labels, "dsm", localizer_preset("tiny", sample_stride=25, lr=1e-2), tmp_path / "part")
    model = load_localizer(tmp_path / "full")
    item = LocalizerDataset(build_sample_set(tiny_store, labels, "dsm", cfg, "train"), labels, "dsm", cfg)[
        np.array([0, 0.3, 0.2, 0.01])
    ]
    png = localization_figure(model, item["online"], item["aerial"], tmp_path / "fig.png")
    assert png.stat().st_size > 10_000


def test_evaluate_baseline_against_truth(tiny_store, cfg) -> None:
    labels = truth_labels(tiny_store, "dsm")
    res = evaluate(tiny_store, NCCBaseline(cfg, "dsm"), labels, "dsm", cfg, max_samples=12)
    assert res.metrics["n"] == len(res.errors) > 0
    # the prior is ~1 m off; the baseline must do clearly better than the prior on this easy world
    assert res.metrics["horizontal"]["rms_m"] < res.info["prior_error"]["rms_m"]
    world = world_truth_labels(tiny_store, "dsm")
    assert world.digest() != labels.digest()


def test_labels_from_a_pose_table(tiny_store, tmp_path) -> None:
    truth = truth_labels(tiny_store, "dsm")
    cols, runs = [], []
    for run, lab in truth.runs.items():
        cols.append(poses_to_columns(lab.t, lab.T_map_vehicle))
        runs.append(np.full(len(lab.t), run))
    table = {k: np.concatenate([c[k] for c in cols]) for k in cols[0]}
    write_table(tmp_path / "poses.parquet", table)  # no run column: assigned by time span
    loaded = labels_from_poses_parquet(tiny_store, tmp_path / "poses.parquet", "dsm")
    for run in truth.runs:
        assert np.allclose(loaded.run(run).T_map_vehicle, truth.run(run).T_map_vehicle, atol=1e-9)


def test_empty_spins_are_a_clear_error(tiny_store, labels, cfg, monkeypatch) -> None:
    def empty(self, k):
        return Spin(
            float(self.timestamps[k]),
            np.zeros((0, 3), np.float32),
            np.zeros(0, np.uint8),
            np.zeros(0, np.uint8),
            np.zeros(0, np.float32),
        )

    monkeypatch.setattr(SpinReader, "__getitem__", empty)
    with pytest.raises(GeoalignError, match="no LiDAR points"):
        OnlineRasterBuilder(tiny_store, labels, cfg).build(tiny_store.run_names[0], 20)
    with pytest.raises(GeoalignError, match="LiDAR points"):
        build_sample_set(tiny_store, labels, "dsm", cfg, "train")  # every spin empty


def test_commands_write_reports_and_reject_bad_names(tiny_store, tmp_path) -> None:
    from geoalign.api import evaluate_localizer, resolve_labels

    res = evaluate_localizer(
        store=tiny_store.root, model="baseline", modality="dsm", preset="tiny", max_samples=4, out=tmp_path, name="ncc"
    )
    assert (tmp_path / "ncc.json").is_file() and "| ncc |" in (tmp_path / "ncc.md").read_text()
    assert res.metrics["n"] == 4
    with pytest.raises(GeoalignError, match="unknown labels"):
        resolve_labels(tiny_store, "no-such-stage", "dsm")
    with pytest.raises(GeoalignError, match="modality"):
        resolve_labels(tiny_store, "truth", "lidar")
    with pytest.raises(GeoalignError, match="no trained model"):
        evaluate_localizer(store=tiny_store.root, model=tmp_path / "missing", preset="tiny")
    with pytest.raises(GeoalignError, match="baseline needs a modality"):
        evaluate_localizer(store=tiny_store, model="baseline", preset="tiny")


def test_a_checkpoint_from_before_a_new_config_field_still_resumes() -> None:
    from geoalign.localize.train import checkpoint_compatible

    cfg = localizer_preset("tiny")
    old = {k: v for k, v in cfg.to_dict().items() if k not in ("yaw_representation", "polar_min_radius_m")}
    ck = {"config": old, "modality": "dsm", "labels": "abc"}
    assert checkpoint_compatible(ck, cfg, "dsm", "abc")  # a field it lacks means that field's default
    assert not checkpoint_compatible(ck, dataclasses.replace(cfg, yaw_representation="polar"), "dsm", "abc")
    assert not checkpoint_compatible(ck, cfg, "rgb", "abc") and not checkpoint_compatible(ck, cfg, "dsm", "other")


def test_a_trained_tiny_model_beats_its_prior(tiny_store, tmp_path) -> None:
    """The end-to-end answer: trained on the truth labels, the model moves held-out priors
    (uniform within ±1 m / ±3°) closer to the truth than they started, in position and in yaw."""
    from geoalign.evaluate.metrics import vehicle_frame_errors

    cfg = localizer_preset("tiny", steps=600, val_every=600, checkpoint_every=600)
    labels = truth_labels(tiny_store, "dsm")
    trained = train(tiny_store, labels, "dsm", cfg, tmp_path / "model")
    res = evaluate(tiny_store, load_localizer(trained.model_path.parent), labels, "dsm", cfg, max_samples=40)
    prior = vehicle_frame_errors(res.truth, res.prior)
    prior_rms = float(np.sqrt(np.mean(prior[:, 0] ** 2 + prior[:, 1] ** 2)))
    assert prior_rms == pytest.approx(res.info["prior_error"]["rms_m"])
    # measured 0.62 m against the prior's 0.83 m, 1.48 deg against 1.74 deg (600 steps, 40 samples)
    assert res.metrics["horizontal"]["rms_m"] < 0.85 * prior_rms
    assert res.metrics["yaw"]["rms_deg"] < np.degrees(np.sqrt(np.mean(prior[:, 2] ** 2)))


def test_sigma_target_error_trains_sigma_on_the_models_own_error(train_set, labels, cfg) -> None:
    """``sigma_target="error"``: the sigma term's target is 1.4826 |mu - mu_hat| (floored), not
    the label's sigma; the default keeps the label's."""
    from geoalign.localize.train import ERROR_TO_SIGMA, _Run

    ds = LocalizerDataset(train_set, labels, "rgb+dsm", cfg)
    batch = [ds[k] for k in fixed_keys(train_set.pool(), 4, cfg, seed=1)]
    b = {k: torch.stack([x[k] for x in batch]) for k in batch[0]}
    losses = {}
    for target in ("labels", "error"):
        run = _Run(dataclasses.replace(cfg, sigma_target=target), "rgb+dsm", torch.device("cpu"))
        with torch.no_grad():
            losses[target], out = run.loss(b)
        floor = torch.as_tensor(cfg.sigma_floor(), dtype=torch.float32)
        own = torch.maximum(ERROR_TO_SIGMA * (out["mu"] - b["target"]).abs(), floor)
        sigma_hat = b["sigma"] if target == "labels" else own
        expected = localization_loss(out["mu"], out["sigma"], b["target"], sigma_hat, cfg.alpha_xy, cfg.alpha_yaw)
        assert float(losses[target]) == pytest.approx(float(expected), rel=1e-6)
    assert float(losses["labels"]) != pytest.approx(float(losses["error"]), rel=1e-3)
    with pytest.raises(GeoalignError, match="sigma_target"):
        localizer_preset("tiny", sigma_target="nll")


@pytest.mark.parametrize("flips", [MIRROR, TURN, MIRROR | TURN])
def test_a_flipped_item_is_the_flipped_problem(train_set, labels, cfg, flips: int) -> None:
    """Mirroring (y -> -y) reverses both inputs' columns and negates the target's y and yaw;
    turning (x, y -> -x, -y) reverses rows and columns and negates x and y. The NCC baseline,
    which knows nothing of it, must then find the flipped answer on the flipped inputs (its cost
    volume flipped in shift and yaw alike), for every item."""
    ds = LocalizerDataset(train_set, labels, "rgb+dsm", cfg)
    ncc = NCCBaseline(cfg, "rgb+dsm")
    keys = fixed_keys(train_set.pool(), 4, cfg, seed=3)
    plain = [ds[k] for k in keys]
    flipped = [ds[np.append(k, flips)] for k in keys]
    sign = np.array([1.0, 1.0, 1.0])
    grid_dims: tuple[int, ...] = ()
    volume_dims: tuple[int, ...] = ()  # (B, K yaw, S x shift, S y shift)
    if flips & MIRROR:
        sign *= [1, -1, -1]
        grid_dims, volume_dims = (-1,), (1, -1)
    if flips & TURN:
        sign *= [-1, -1, 1]
        grid_dims = tuple(sorted({-2, -1} ^ set(grid_dims)))
        volume_dims = tuple(sorted({-2, -1} ^ set(volume_dims)))
    for a, b in zip(plain, flipped):
        assert torch.equal(b["online"], a["online"].flip(grid_dims))
        assert torch.equal(b["aerial"], a["aerial"].flip(grid_dims))
        assert np.allclose(b["target"].numpy(), a["target"].numpy() * sign)
    out_a = ncc(torch.stack([a["online"] for a in plain]), torch.stack([a["aerial"] for a in plain]))
    out_b = ncc(torch.stack([b["online"] for b in flipped]), torch.stack([b["aerial"] for b in flipped]))
    assert torch.allclose(out_b["ncc"], out_a["ncc"].flip(volume_dims), atol=1e-4)
    assert np.allclose(out_b["mu"].numpy(), out_a["mu"].numpy() * sign, atol=1e-4)
    # and the answer is near the target on both (the baseline works on this easy world)
    err_a = np.abs(out_a["mu"].numpy() - np.stack([a["target"].numpy() for a in plain]))[:, :2]
    err_b = np.abs(out_b["mu"].numpy() - np.stack([b["target"].numpy() for b in flipped]))[:, :2]
    assert np.allclose(err_a, err_b, atol=1e-3) and np.median(err_a) < 0.5


def test_training_keys_flip_with_the_configured_probabilities(train_set, cfg) -> None:
    pool = train_set.pool()
    plain = np.concatenate([batch_keys(pool, s, 8, cfg, 0) for s in range(50)])
    mixed_cfg = dataclasses.replace(cfg, mirror_probability=0.5, turn_probability=0.25)
    mixed = np.concatenate([batch_keys(pool, s, 8, mixed_cfg, 0) for s in range(50)])
    assert (plain[:, 4] == 0).all()
    assert np.array_equal(plain[:, :4], mixed[:, :4])  # same samples and perturbations
    flips = mixed[:, 4].astype(int)
    assert 0.4 < ((flips & MIRROR) > 0).mean() < 0.6 and 0.15 < ((flips & TURN) > 0).mean() < 0.35
    with pytest.raises(GeoalignError, match="turn_probability"):
        dataclasses.replace(cfg, turn_probability=1.5)
