"""Training runs end to end on tiny models: outputs, history, fine-tuning transfer, resume, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from fmae_eval.database.selection import ScenarioSelection
from fmae_eval.errors import FmaeError
from fmae_eval.models import ForecastModel, load_model, save_checkpoint
from fmae_eval.models.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    is_encoder_tensor,
)
from fmae_eval.models.sizes import forecast_config
from tests.models.helpers import lightning_checkpoint, random_state_dict
from tests.trainers.helpers import make_db, random_reader, rows, sample_for, tiny_config
from trainers.config import TrainConfig
from trainers.finetune import read_init, transfer_encoder
from trainers.state import partial_dir
from trainers.training import train


@pytest.fixture
def db(tmp_path: Path) -> Path:
    return make_db(tmp_path / "fmae.duckdb")


def _nothing_left(db: Path, out: Path, name: str) -> None:
    assert not out.exists() and not partial_dir(out).exists()
    assert rows(db, "select count(*) from train_runs where name = ?", [name]) == [(0,)]
    assert rows(db, "select count(*) from train_epochs where run_name = ?", [name]) == [(0,)]


def test_scratch_run_writes_checkpoints_and_history(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "runs" / "scratch1"
    out.parent.mkdir()
    result = train(tiny_config(db, out), reader=random_reader)
    assert sorted(p.name for p in out.iterdir()) == ["best.ckpt", "config.json", "last.ckpt", "state.pt"]
    assert not partial_dir(out).exists()
    model, info = load_model(out / "last.ckpt")
    assert isinstance(model, ForecastModel) and info.train_run["epoch"] == 1
    _, best_info = load_model(out / "best.ckpt")
    assert best_info.train_run["epoch"] == result.best["epoch"]

    run = rows(db, "select phase, status, num_train_scenarios, num_val_scenarios, world_size, device, "
                   "epochs_completed, best_epoch, best_checkpoint, run_dir, config->>'$.recipe.lr' "
                   "from train_runs where name = 'scratch1'")
    assert run == [("scratch", "finished", 24, 8, 1, "cpu", 2, result.best["epoch"],
                    str((out / "best.ckpt").resolve()), str(out.resolve()), "0.001")]
    epochs = rows(db, "select epoch, lr, train_loss, train_terms['reg_loss'], minADE6, minFDE6, MR1, "
                      "data_wait_share, is_best from train_epochs where run_name = 'scratch1' order by epoch")
    assert [e[0] for e in epochs] == [0, 1]
    assert [e[-1] for e in epochs].count(True) == 1
    for epoch, row in zip(result.history, epochs):
        assert row[2] == pytest.approx(epoch["train"]["loss"]) and row[5] == pytest.approx(epoch["val"]["minFDE6"])
        assert 0.0 <= row[7] < 1.0 and row[4] > 0 and row[3] > 0


def test_pretrain_then_finetune_records_the_transfer(db: Path, tmp_path: Path) -> None:
    pre = train(tiny_config(db, tmp_path / "pre", phase="pretrain", epochs=1), reader=random_reader)
    assert rows(db, "select minFDE6 is null, val_terms['lane_loss'] > 0 from train_epochs "
                    "where run_name = 'pre'") == [(True, True)]
    init = pre.out / "last.ckpt"
    fine = train(tiny_config(db, tmp_path / "fine", phase="finetune", epochs=1, init=init), reader=random_reader)
    report = json.loads((fine.out / "transfer.json").read_text())
    model = ForecastModel(read_init(init, 0.2).model_config)
    encoder = [n for n in model.state_dict() if is_encoder_tensor(n)]
    assert report["loaded"] == sorted(encoder)
    assert {n.split(".")[0] for n in report["left_at_init"]} == {"decoder", "dense_predictor"}
    assert "decoder_blocks.0.attn.in_proj_weight" in report["ignored"]
    assert rows(db, "select init_format, transfer_loaded, transfer_left_at_init, transfer_ignored from train_runs "
                    "where name = 'fine'") == [("fmae", report["loaded_count"], report["left_at_init_count"],
                                                report["ignored_count"])]


def test_finetune_takes_the_papers_lightning_checkpoint(tmp_path: Path) -> None:
    path = tmp_path / "mae.ckpt"
    state = random_state_dict("pretrain")
    torch.save(lightning_checkpoint(state), path)
    init = read_init(path)
    model = ForecastModel(init.model_config)
    transfer, source_format = transfer_encoder(model, path)
    assert source_format == "lightning" and len(transfer.loaded) > 0
    assert torch.equal(model.state_dict()["blocks.0.attn.in_proj_weight"], state["blocks.0.attn.in_proj_weight"])


def test_the_transfer_takes_the_checkpoint_read_init_read(db: Path, tmp_path: Path) -> None:
    path = tmp_path / "mae.ckpt"
    state = random_state_dict("pretrain")
    torch.save(lightning_checkpoint(state), path)
    init = read_init(path)
    path.unlink()  # not read again
    model = ForecastModel(init.model_config)
    transfer, source_format = transfer_encoder(model, init)
    assert source_format == "lightning" and len(transfer.loaded) > 0
    assert torch.equal(model.state_dict()["blocks.0.attn.in_proj_weight"], state["blocks.0.attn.in_proj_weight"])
    config = TrainConfig(phase="finetune", db=db, out=tmp_path / "fine", model=init.model_config, init=path,
                         init_checkpoint=init)
    assert "init_checkpoint" not in config.to_dict() and config.to_dict()["init"] == str(path)
    with pytest.raises(ValueError, match="the init checkpoint read must be the one of --init"):
        TrainConfig(phase="finetune", db=db, out=tmp_path / "fine", model=init.model_config,
                    init=tmp_path / "other.ckpt", init_checkpoint=init)


def test_a_forecasting_checkpoint_is_refused_for_finetuning(tmp_path: Path) -> None:
    model = ForecastModel(forecast_config("tiny"))
    path = save_checkpoint(tmp_path / "forecast.ckpt", model, "forecast", model.config, None)
    with pytest.raises(CheckpointError, match="is a forecast checkpoint, but fine-tuning starts from a pre-training"):
        read_init(path)


def test_finetuning_fails_when_no_encoder_tensor_matches(tmp_path: Path) -> None:
    path = tmp_path / "decoder_only.pt"
    torch.save({"decoder_embed.weight": torch.zeros(16, 16)}, path)  # a pre-training state dict, no encoder
    model = ForecastModel(forecast_config("tiny"))
    with pytest.raises(CheckpointMismatchError, match="no encoder tensor matched"):
        transfer_encoder(model, path)


def test_empty_selection_is_one_clear_error(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "empty"
    config = tiny_config(db, out, train=ScenarioSelection(split="train", cities=("atlantis",)))
    with pytest.raises(FmaeError, match="training scenarios: .*no scenarios match split train; cities atlantis"):
        train(config, reader=random_reader)
    _nothing_left(db, out, "empty")


def test_overlapping_train_and_validation_is_refused(db: Path, tmp_path: Path) -> None:
    config = tiny_config(db, tmp_path / "overlap", val=ScenarioSelection(where="scenario_id < 's003'"))
    with pytest.raises(FmaeError, match="3 scenarios are in both"):
        train(config, reader=random_reader)


def test_nan_loss_stops_naming_the_scenario_and_leaves_nothing(db: Path, tmp_path: Path) -> None:
    def poisoned(db_path: Path, ids):
        samples = random_reader(db_path, ids)
        for sample in samples:
            if sample["scenario_id"] == "s005":
                sample["x"][0, 10, 0] = float("nan")
        return samples

    out = tmp_path / "nan"
    with pytest.raises(FmaeError, match=r"training (loss|gradient) became NaN/inf at epoch 1, step \d, non-finite input "
                       r"values in scenario\(s\) s005;"):
        train(tiny_config(db, out), reader=poisoned)
    _nothing_left(db, out, "nan")


def test_resume_continues_bit_exactly(db: Path, tmp_path: Path) -> None:
    whole = train(tiny_config(db, tmp_path / "whole", epochs=2), reader=random_reader)

    class Killed(KeyboardInterrupt):
        pass

    def kill_after_first(epoch: int) -> None:
        if epoch == 0:
            raise Killed

    out = tmp_path / "killed"
    config = tiny_config(db, out, epochs=2, name="whole-resumed")
    with pytest.raises(Killed):
        train(config, reader=random_reader, on_epoch_end=kill_after_first)
    assert not out.exists() and (partial_dir(out) / "state.pt").exists()
    assert rows(db, "select status from train_runs where name = 'whole-resumed'") == [("running",)]
    with pytest.raises(FmaeError, match="pass --resume to continue it"):
        train(config, reader=random_reader)

    resumed = train(config, resume=True, reader=random_reader)
    assert resumed.epochs_completed == 2 and [r["epoch"] for r in resumed.history] == [1]
    a = torch.load(whole.out / "last.ckpt", weights_only=True)["state_dict"]
    b = torch.load(out / "last.ckpt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    sql = ("select epoch, lr, train_loss, val_loss, minFDE6, is_best from train_epochs where run_name = ? "
           "order by epoch")
    assert rows(db, sql, ["whole"]) == rows(db, sql, ["whole-resumed"])
    assert rows(db, "select status, epochs_completed from train_runs where name = 'whole-resumed'") == [("finished", 2)]


def test_resume_refuses_other_settings(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "r"
    config = tiny_config(db, out, epochs=2)

    def stop(epoch: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(config, reader=random_reader, on_epoch_end=stop)
    other = tiny_config(db, out, epochs=2, seed=7)
    with pytest.raises(FmaeError, match="these differ: seed"):
        train(other, resume=True, reader=random_reader)


def test_the_time_budget_stops_after_an_epoch(db: Path, tmp_path: Path) -> None:
    from trainers.config import Recipe

    config = tiny_config(db, tmp_path / "budget", epochs=5, recipe=Recipe(epochs=5, batch_size=8, warmup_epochs=1,
                                                                        time_budget_s=0.0))
    result = train(config, reader=random_reader)
    assert result.epochs_completed == 1
    assert rows(db, "select stop_reason, epochs_completed from train_runs where name = 'budget'") == [("time budget", 1)]


def test_same_sample_for_an_id() -> None:
    assert torch.equal(sample_for("s001")["x"], sample_for("s001")["x"])


def test_bf16_autocast_trains_on_cpu(db: Path, tmp_path: Path) -> None:
    result = train(tiny_config(db, tmp_path / "bf16", epochs=1, bf16=True), reader=random_reader)
    assert result.epochs_completed == 1


def test_an_older_multiagent_run_resumes_though_its_config_has_no_steps(db: Path, tmp_path: Path) -> None:
    # the joint head's config gained its task's steps (MultiAgentConfig.history_steps / future_steps, once
    # WomdConfig's): an unfinished multi-agent run of an fmae before them saved a model without them
    from fmae_eval.models.sizes import multiagent_config
    from trainers.state import CONFIG_FILE, check_run_folder, settings_differences

    out = tmp_path / "ma"
    config = tiny_config(db, out, model=multiagent_config("tiny", 0.2))
    older = config.resume_key()
    older["model"] = {k: v for k, v in older["model"].items() if k not in ("history_steps", "future_steps")}
    partial_dir(out).mkdir()
    (partial_dir(out) / CONFIG_FILE).write_text(json.dumps({"config": {}, "resume_key": older}))
    assert settings_differences(older, config.resume_key()) == [
        "model.future_steps (unset in the run, 60 now)", "model.history_steps (unset in the run, 50 now)"]
    check_run_folder(out, True, config.resume_key(), config.read_resume_key)  # read as this fmae reads it
    other = tiny_config(db, out, model=multiagent_config("tiny", 0.2), seed=7)  # what differs is still named
    with pytest.raises(FmaeError, match=r"these differ: seed \(0 in the run, 7 now\)$"):
        check_run_folder(out, True, other.resume_key(), other.read_resume_key)
