"""The synthetic scenarios: the extractor against the reference implementation, and collate."""

from __future__ import annotations

from pathlib import Path

import torch

from fmae_eval.database.db import connect
from fmae_eval.features import extract_batch, extract_features, storage_ranges
from tests.features.helpers import assert_matches_reference, synth_scenario_dirs
from tests.features.reference import reference_features


def test_synthetic_scenarios_match_the_reference(synth_db: Path, synth_dataset: Path) -> None:
    dirs = synth_scenario_dirs(synth_dataset)
    con = connect(synth_db, read_only=True)
    try:
        samples = extract_features(con, [d.name for d in dirs])
    finally:
        con.close()
    assert len(samples) == len(dirs) == 8
    for scenario_dir, sample in zip(dirs, samples):
        assert_matches_reference(sample, reference_features(scenario_dir))


def test_batches_of_any_size_give_the_same_features(synth_db: Path) -> None:
    con = connect(synth_db, read_only=True)
    try:
        ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1 desc").fetchall()]
        together, _ = extract_batch(con, ids)
        alone = [extract_batch(con, [i])[0][0] for i in ids[:3]]
        ranged, _ = extract_batch(con, ids[:4], storage_ranges(con))  # scans limited to the rows' span
    finally:
        con.close()
    assert [f.scenario_id for f in together] == ids  # the requested order
    for a, b in [*zip(together, alone), *zip(together, ranged)]:
        assert a.track_ids == b.track_ids
        for key, value in a.arrays.items():
            assert (value == b.arrays[key]).all(), key


def test_samples_collate_into_model_batches(synth_db: Path) -> None:
    from fmae_eval.models.batch import collate, validate_sample

    con = connect(synth_db, read_only=True)
    try:
        ids = [r[0] for r in con.execute("select scenario_id from scenarios order by 1").fetchall()]
        samples = extract_features(con, ids)
    finally:
        con.close()
    counts = [validate_sample(s) for s in samples]
    batch = collate(samples)
    assert batch["num_actors"].tolist() == [n for n, _ in counts]
    assert batch["num_lanes"].tolist() == [m for _, m in counts]
    assert batch["x_key_padding_mask"].shape == (len(samples), max(n for n, _ in counts))
    assert batch["scenario_id"] == ids
    assert batch["track_ids"] == [s["track_ids"] for s in samples]
    assert torch.equal(batch["x_centers"][:, 0], torch.zeros(len(samples), 2))  # every focal agent at the origin
