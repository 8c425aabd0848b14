"""The same inputs and seed give the same training, bit for bit, whatever the machine's load.

Two `make demo` runs of one commit once gave minFDE6 11.03 m and 11.59 m: the type-embedding
lookup's backward (plain indexing, `index_put_` with accumulate) added the tokens' gradients into the
table with atomic adds over the CPU threads once a batch had enough tokens, so the sums' last bits
followed the threads' timing and the runs drifted apart. Each test here uses batches large enough for
that parallel path (tokens x embedding width above torch's grain of 32,768 elements) and more threads
than the machine's two cores, so that the threads interleave differently from one repeat to the next.
"""

from __future__ import annotations

import shutil
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
import torch

from fmae_eval.models import fast
from fmae_eval.models.batch import collate
from tests.models.helpers import TINY_FORECAST, TINY_PRETRAIN, random_sample
from tests.trainers.helpers import make_db, rows, tiny_config
from trainers.config import Recipe
from trainers.phases import FORECAST, PRETRAIN, build_model
from trainers.training import train

THREADS = 4  # more than the machine's cores: the threads' interleaving changes between repeats
REPEATS = 12
AGENTS = 60  # per scenario: 48 scenarios x 60 agents x 16 dims > the grain of 32,768
LANES = 8
BATCH = 48


@pytest.fixture
def threads() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _sample(scenario_id: str) -> dict[str, Any]:
    seed = zlib.crc32(scenario_id.encode())
    return random_sample(AGENTS, LANES, torch.Generator().manual_seed(seed), scenario_id)


def _crowded_reader(db: Path, scenario_ids: Sequence[str]) -> list[dict[str, Any]]:
    """A feature reader of crowded scenes: the same sample for an id every time."""
    return [_sample(i) for i in scenario_ids]


def _gradients(model: torch.nn.Module, stepped: torch.nn.Module, phase, batch: dict) -> dict[str, torch.Tensor]:
    torch.manual_seed(1)  # drop path and masking draw the same every time
    model.zero_grad(set_to_none=True)
    phase.step(stepped, batch)["loss"].backward()
    return {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("kind", ["forecast", "pretrain"])
@pytest.mark.parametrize("path", ["fast", "reference"])
def test_a_training_step_gives_the_same_gradients_every_time(kind: str, path: str, threads: None) -> None:
    config, phase = (TINY_FORECAST, FORECAST) if kind == "forecast" else (TINY_PRETRAIN, PRETRAIN)
    torch.manual_seed(0)
    model = build_model(config)
    model.train()
    stepped = fast.training_forward(model) if path == "fast" else model
    batch = collate([_sample(f"s{i:03d}") for i in range(BATCH)])
    first = _gradients(model, stepped, phase, batch)
    for _ in range(REPEATS):
        again = _gradients(model, stepped, phase, batch)
        differ = [name for name in first if not torch.equal(first[name], again[name])]
        assert differ == [], f"gradients differ between two identical steps: {differ}"


def _state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["state_dict"]


def test_two_trainings_from_one_database_are_equal(tmp_path: Path, threads: None) -> None:
    template = make_db(tmp_path / "template.duckdb", num_train=2 * BATCH, num_val=8)
    outs = []
    for name in ("first", "second"):
        db = tmp_path / f"{name}.duckdb"
        shutil.copyfile(template, db)
        out = tmp_path / name
        config = tiny_config(db, out, epochs=2, name="run",
                             recipe=Recipe(epochs=2, batch_size=BATCH, warmup_epochs=1))
        train(config, reader=_crowded_reader)
        outs.append((db, out))
    (db_a, out_a), (db_b, out_b) = outs
    for checkpoint in ("last.ckpt", "best.ckpt"):
        a, b = _state(out_a / checkpoint), _state(out_b / checkpoint)
        assert a.keys() == b.keys()
        differ = [name for name in a if not torch.equal(a[name], b[name])]
        assert differ == [], f"{checkpoint}: tensors differ between two equal trainings: {differ}"
    epochs = ("select * exclude (wall_s, scenarios_per_s, data_wait_share, recorded_at) from train_epochs "
              "order by epoch")
    assert rows(db_a, epochs) == rows(db_b, epochs)
    assert len(rows(db_a, epochs)) == 2
