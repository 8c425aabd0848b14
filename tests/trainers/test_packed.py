"""The streaming feature source: a feature pack gives the samples, the batches and the training of the in-memory path."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from rich.console import Console

from fmae_eval.database.db import Database
from fmae_eval.database.selection import ScenarioSelection
from fmae_eval.distributed import Dist
from fmae_eval.features.dataset import read_cached
from fmae_eval.features.packed import PackedFeatures, write_pack
from fmae_eval.features.sample import FeatureError
from tests.trainers.helpers import NUM_TRAIN, NUM_VAL, tiny_config
from trainers import data as data_module
from trainers.data import PackedReader, ScenarioSamples, choose_reader, read_cached_features, train_loader
from trainers.training import train

TRAIN, VAL = ScenarioSelection(split="train"), ScenarioSelection(split="val")
QUIET = Console(stderr=True, quiet=True)


def _ids(db: Path) -> list[str]:
    with Database(db).reader() as con:
        return [r[0] for r in con.execute("select scenario_id from scenarios where split = 'train' order by 1").fetchall()]


def _assert_same_sample(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key, value in a.items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == b[key].dtype and torch.equal(value, b[key]), key
        else:
            assert value == b[key], key


def test_a_pack_holds_the_cached_samples(feature_db: Path, tmp_path: Path) -> None:
    ids = list(reversed(_ids(feature_db)))  # any order, kept
    cached = read_cached(Database(feature_db), ids)
    pack = PackedFeatures(write_pack(Database(feature_db), ids, tmp_path / "pack"))
    assert len(pack) == len(cached) == NUM_TRAIN
    for i in range(len(ids)):
        _assert_same_sample(pack[i], cached.sample(i))
    with pytest.raises(IndexError):
        pack[len(ids)]


def test_a_pack_refuses_scenarios_without_current_features(feature_db: Path, tmp_path: Path) -> None:
    with pytest.raises(FeatureError, match="1 of 2 scenarios have no current features: scenario nope"):
        write_pack(Database(feature_db), [_ids(feature_db)[0], "nope"], tmp_path / "pack")


def test_the_same_seed_gives_the_same_batches_in_memory_and_streamed(feature_db: Path, tmp_path: Path) -> None:
    db = Database(feature_db)
    ids = _ids(feature_db)
    packed = PackedReader(data_module.pack_features(db, TRAIN, VAL, QUIET).folder)
    one_process = Dist(0, 1, 0, torch.device("cpu"), False)
    memory = train_loader(ScenarioSamples(read_cached_features(db, ids)), 4, one_process, seed=7, workers=0)
    streamed = train_loader(ScenarioSamples(packed(db, ids)), 4, one_process, seed=7, workers=2)
    for epoch in range(2):
        memory.sampler.set_epoch(epoch)
        streamed.sampler.set_epoch(epoch)
        pairs = list(zip(memory, streamed, strict=True))
        assert len(pairs) == NUM_TRAIN // 4
        for a, b in pairs:
            _assert_same_sample(a, b)
    packed.remove()
    assert not packed.folder.exists()


def test_training_streamed_equals_training_in_memory(feature_db: Path, tmp_path: Path) -> None:
    db = Database(feature_db)
    reader = choose_reader(db, TRAIN, VAL, QUIET, stream_min=0)  # stream even this small selection
    assert isinstance(reader, PackedReader) and choose_reader(db, TRAIN, VAL, QUIET) is read_cached_features
    in_memory = train(tiny_config(feature_db, tmp_path / "memory", epochs=2, name="memory"),
                      reader=read_cached_features, console=QUIET)
    streamed = train(tiny_config(feature_db, tmp_path / "streamed", epochs=2, name="streamed"),
                     reader=reader, console=QUIET)
    for a, b in zip(in_memory.history, streamed.history, strict=True):
        assert a["train"] == b["train"] and a["val"] == b["val"]
    reader.remove()


def test_a_large_selection_trains_from_a_pack_that_is_removed_at_the_end(feature_db: Path, tmp_path: Path,
                                                                          monkeypatch) -> None:
    monkeypatch.setattr(data_module, "STREAM_MIN_SCENARIOS", 1)
    seen = []
    real = data_module.PackedReader.__call__

    def recording(self, db, ids):
        seen.append(len(ids))
        return real(self, db, ids)

    monkeypatch.setattr(data_module.PackedReader, "__call__", recording)
    result = train(tiny_config(feature_db, tmp_path / "run", epochs=1), console=QUIET)
    assert result.epochs_completed == 1 and sorted(seen) == [NUM_VAL, NUM_TRAIN]
    assert list(feature_db.parent.glob(f".{feature_db.name}.train-features-*")) == []
