"""The feature cache: build, read back, invalidation, failures, and read-only readers."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader

from fmae_eval.database.db import Database, connect
from fmae_eval.features import FeatureError, constants, extract_features
from fmae_eval.features.cache import FeatureBuildConfig, build_features, feature_status
from fmae_eval.features.dataset import FeatureDataset, load_features, read_cached
from fmae_eval.ingest.loop import IngestConfig
from fmae_eval.sources.av2.discover import discover_av2
from fmae_eval.sources.av2.ingest import ingest_av2


def _ids(db: Path, split: str | None = None) -> list[str]:
    con = connect(db, read_only=True)
    try:
        return [r[0] for r in con.execute(
            "select scenario_id from scenarios where ? is null or split = ? order by 1", [split, split]).fetchall()]
    finally:
        con.close()


def _build(db: Path, ids=None, **config):
    con = connect(db)
    try:
        return build_features(con, ids, None, FeatureBuildConfig(**config))
    finally:
        con.close()


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key, value in a.items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == b[key].dtype and torch.equal(value, b[key]), key
        else:
            assert value == b[key], key


@pytest.fixture
def db(synth_db: Path, tmp_path: Path) -> Path:
    """A writable copy of the synthetic database."""
    copy = tmp_path / "copy.duckdb"
    shutil.copy(synth_db, copy)
    return copy


@pytest.fixture
def broken(db: Path) -> tuple[Path, str]:
    """The copy with one scenario's focal state at the current step deleted."""
    scenario_id = _ids(db, "val")[0]
    con = connect(db)
    try:
        con.execute(
            "delete from object_states o using scenarios s where o.scenario_id = s.scenario_id "
            "and o.track_id = s.focal_track_id and o.timestep = 49 and s.scenario_id = ?", [scenario_id])
    finally:
        con.close()
    return db, scenario_id


def test_the_cache_blob_layout_of_this_feature_version() -> None:
    """The blob layout follows from the models' sample contract; a change there must come with a new
    FEATURE_VERSION (and this list), or blobs cached by the old layout would be read wrongly."""
    from fmae_eval.features.sample import TENSOR_LAYOUT, blob_size

    assert constants.FEATURE_VERSION == 1
    assert [(s.key, s.per, s.shape, s.dtype.str) for s in TENSOR_LAYOUT] == [
        ("x", "agents", (50, 2), "<f4"), ("y", "agents", (60, 2), "<f4"),
        ("x_positions", "agents", (50, 2), "<f4"), ("x_centers", "agents", (2,), "<f4"),
        ("x_angles", "agents", (110,), "<f4"), ("x_velocity", "agents", (110,), "<f4"),
        ("x_velocity_diff", "agents", (50,), "<f4"), ("lane_positions", "lanes", (20, 2), "<f4"),
        ("lane_centers", "lanes", (2,), "<f4"), ("lane_angles", "lanes", (), "<f4"),
        ("lane_attr", "lanes", (3,), "<f4"), ("x_attr", "agents", (3,), "|u1"),
        ("x_padding_mask", "agents", (110,), "|b1"), ("lane_padding_mask", "lanes", (20,), "|b1"),
    ]
    assert blob_size(1, 1) == 4 * (100 + 120 + 100 + 2 + 110 + 110 + 50 + 40 + 2 + 1 + 3) + 3 + 110 + 20


def test_cached_features_equal_extracted_ones(db: Path) -> None:
    summary = _build(db, batch_size=3)
    ids = _ids(db)
    assert (summary.built, summary.skipped_current, summary.failed) == (len(ids), 0, 0)
    con = connect(db, read_only=True)
    try:
        fresh = extract_features(con, ids)
    finally:
        con.close()
    cached = load_features(Database(db), ids)
    for a, b in zip(cached, fresh):
        _assert_same(a, b)
    assert [s["scenario_id"] for s in load_features(Database(db), split="val")] == _ids(db, "val")


def test_second_build_skips_current_features_and_rebuild_does_not(db: Path) -> None:
    _build(db)
    assert _build(db).skipped_current == 8
    summary = _build(db, rebuild=True, split="train")
    assert (summary.built, summary.skipped_current) == (6, 0)


def test_the_builds_batches_do_not_checkpoint_and_the_build_ends_with_one(db: Path) -> None:
    """A checkpoint rewrites blobs written before it (DuckDB rewrites the row group it appended to and merges
    small ones), so a build checkpointing after every batch slowed as the cache grew (docs/cluster.md). Under a
    threshold a batch passes (as 256 scenarios pass the default 16 MiB) the build's commits still leave their
    rows in the WAL, the build ends with one checkpoint, and the connection's setting is restored."""
    wal = Path(f"{db}.wal")
    con = connect(db)
    try:
        con.execute("set checkpoint_threshold = '1KB'")
        threshold = con.execute("select current_setting('checkpoint_threshold')").fetchall()
        sizes: list[int] = []
        for config in (FeatureBuildConfig(batch_size=2), FeatureBuildConfig(batch_size=2, rebuild=True)):
            sizes.clear()
            summary = build_features(con, None, lambda n: sizes.append(wal.stat().st_size if wal.exists() else 0),
                                     config)
            assert summary.built == 8
            assert len(sizes) == 4 and sizes[0] > 0 and sizes == sorted(set(sizes)), sizes  # the WAL grows
            assert not wal.exists() or wal.stat().st_size == 0  # checkpointed at the end
            assert con.execute("select current_setting('checkpoint_threshold')").fetchall() == threshold
        assert con.execute("select count(*), count(distinct scenario_id) from scenario_features").fetchall() == [(8, 8)]
    finally:
        con.close()


def test_a_new_feature_version_invalidates_the_cache(db: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _build(db)
    monkeypatch.setattr(constants, "FEATURE_VERSION", constants.FEATURE_VERSION + 1)
    con = connect(db, read_only=True)
    try:
        assert feature_status(con).stale == 8
    finally:
        con.close()
    with pytest.raises(FeatureError, match=r"extractor version \d+, this one is \d+.*fmae features build"):
        load_features(Database(db), _ids(db)[:1])
    assert _build(db, split="val").built == 2  # rebuilt on demand
    assert len(load_features(Database(db), split="val")) == 2
    con = connect(db, read_only=True)
    try:
        versions = dict(con.execute("select scenario_id, feature_version from scenario_features").fetchall())
    finally:
        con.close()
    assert sorted(versions.values()) == [constants.FEATURE_VERSION - 1] * 6 + [constants.FEATURE_VERSION] * 2


def test_reingesting_a_scenario_invalidates_its_features(db: Path, synth_dataset: Path) -> None:
    _build(db)
    con = connect(db)
    try:
        ingest_av2(con, discover_av2([synth_dataset / "val"]), IngestConfig(replace=True, workers=1))
        assert feature_status(con).stale == 2
    finally:
        con.close()
    with pytest.raises(FeatureError, match="older than the scenario's latest ingest"):
        read_cached(Database(db), _ids(db, "val"))
    assert _build(db).built == 2


def test_a_scenario_that_cannot_be_featurised_is_named_and_recorded(broken: tuple[Path, str]) -> None:
    db, bad_id = broken
    con = connect(db, read_only=True)
    try:
        with pytest.raises(FeatureError, match=rf"scenario {bad_id}: focal track \S+ has no state at the current step"):
            extract_features(con, [bad_id])
    finally:
        con.close()
    summary = _build(db)
    assert summary.built == 7 and [f.scenario_id for f in summary.failures] == [bad_id]
    con = connect(db, read_only=True)
    try:
        errors = con.execute("select scenario_id, error from feature_errors").fetchall()
        status = feature_status(con)
    finally:
        con.close()
    assert errors == [(bad_id, summary.failures[0].error)]
    assert (status.current, status.failed, status.missing) == (7, 1, 0)
    with pytest.raises(FeatureError, match=rf"scenario {bad_id}: cannot be featurised"):
        load_features(Database(db), [bad_id])
    split = read_cached(Database(db), split="val")  # a split read leaves the failed scenario out, and says so
    assert split.skipped_failed == [bad_id] and len(split) == 1


def test_a_scenario_shorter_than_the_history_is_named(db: Path) -> None:
    short_id = _ids(db, "train")[0]
    con = connect(db)
    try:
        con.execute("delete from object_states where scenario_id = ? and timestep >= 40", [short_id])
        summary = build_features(con)
    finally:
        con.close()
    assert [f.message() for f in summary.failures] == [
        f"scenario {short_id}: has 40 distinct timesteps; features need at least 50 (the current step is index 49); "
        "re-ingest the complete scenario or leave it out"
    ]
    assert summary.built == 7


def test_a_scenario_without_lanes_keeps_only_its_focal_agent(db: Path) -> None:
    from fmae_eval.models.batch import collate

    scenario_id = _ids(db)[0]
    con = connect(db)
    try:
        con.execute("delete from lane_segments where scenario_id = ?", [scenario_id])
        sample = extract_features(con, [scenario_id])[0]
    finally:
        con.close()
    assert sample["lane_positions"].shape == (0, 20, 2) and sample["lane_attr"].shape == (0, 3)
    assert sample["x"].shape[0] == 1  # every other agent is 5 m or more from every (absent) lane point
    assert collate([sample])["lane_key_padding_mask"].tolist() == [[True]]


def test_unknown_and_unbuilt_scenarios_are_named(db: Path) -> None:
    with pytest.raises(FeatureError, match=r"scenario nope: not in the database"):
        load_features(Database(db), ["nope"])
    with pytest.raises(FeatureError, match=r"8 of 8 scenarios have no current features.*no cached features"):
        FeatureDataset(Database(db))
    summary = _build(db, ["nope"])
    assert summary.failures[0].scenario_id == "nope" and "ingest it first" in summary.failures[0].error


@pytest.mark.parametrize("preload", [True, False])
def test_dataset_reads_read_only_and_collates(db: Path, preload: bool) -> None:
    from fmae_eval.models.batch import collate

    _build(db)
    dataset = FeatureDataset(Database(db), split="train", preload=preload)
    assert len(dataset) == 6
    loader = DataLoader(dataset, batch_size=4, collate_fn=collate, num_workers=0 if preload else 1)
    batches = list(loader)
    assert [b["x"].shape[0] for b in batches] == [4, 2]
    ids = [i for b in batches for i in b["scenario_id"]]
    assert ids == _ids(db, "train")
    _assert_same(dataset[0], load_features(Database(db), ids[:1])[0])
    dataset.close()
    con = connect(db)  # no reader left holding the file: a writer can open it
    con.close()
