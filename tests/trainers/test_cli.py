"""`fmae train ...` and `fmae experiment ...` through typer's CliRunner."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

import trainers.data
from fmae_eval.cli import app
from fmae_eval.models import ForecastModel, save_checkpoint
from fmae_eval.models.sizes import forecast_config
from tests.trainers.helpers import make_db, random_reader, rows

runner = CliRunner()
TINY = ["--size", "tiny", "--batch-size", "8", "--warmup-epochs", "0"]


@pytest.fixture
def db(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setattr(trainers.data, "read_cached_features", random_reader)
    # the scenarios have no object states to featurise: the random reader stands in for the cache
    monkeypatch.setattr(trainers.data, "build_missing_features", lambda *args, **kwargs: 0)
    return make_db(tmp_path / "fmae.duckdb")


def test_train_scratch_by_city_prints_progress_and_metrics(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "by-city"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(out), "--epochs", "1", *TINY,
                                 "--cities", "miami,pittsburgh,austin", "--val-split", "",
                                 "--val-cities", "dearborn,palo-alto,washington-dc"])
    assert result.exit_code == 0, result.output
    assert "scenarios/s" in result.output and "minFDE6" in result.output
    assert rows(db, "select num_train_scenarios, num_val_scenarios from train_runs") == [(12, 15)]
    assert (out / "best.ckpt").exists()


@pytest.mark.parametrize(
    ("where", "message"),
    [
        ("scenario_id in (select run_name from train_epochs)", "subqueries are not allowed"),
        ("1 = 1; drop table scenarios", "not a valid SQL expression"),
        ("no_such_column > 3", "unknown column no_such_column"),
    ],
)
def test_bad_where_is_one_line_and_writes_nothing(db: Path, tmp_path: Path, where: str, message: str) -> None:
    out = tmp_path / "bad"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(out), *TINY, "--where", where])
    assert result.exit_code == 2
    assert message in result.output and result.output.startswith("error:")
    assert not out.exists() and not (tmp_path / ".bad.partial").exists()


def test_finetune_refuses_a_forecasting_checkpoint(db: Path, tmp_path: Path) -> None:
    model = ForecastModel(forecast_config("tiny"))
    ckpt = save_checkpoint(tmp_path / "forecast.ckpt", model, "forecast", model.config, None)
    result = runner.invoke(app, ["train", "finetune", "--db", str(db), "--out", str(tmp_path / "ft"),
                                 "--init", str(ckpt)])
    assert result.exit_code == 2
    assert "is a forecast checkpoint, but fine-tuning starts from a pre-training one" in result.output


def test_missing_database_is_a_clear_error(tmp_path: Path) -> None:
    result = runner.invoke(app, ["train", "scratch", "--db", str(tmp_path / "none.duckdb"), "--out",
                                 str(tmp_path / "x")])
    assert result.exit_code == 2 and "no such database" in result.output


def test_experiment_prints_the_table(db: Path, tmp_path: Path) -> None:
    out = tmp_path / "exp"
    result = runner.invoke(app, ["experiment", "pretrain-vs-scratch", "--db", str(db), "--out", str(out),
                                 "--size", "tiny", "--pretrain-epochs", "1", "--finetune-epochs", "1",
                                 "--warmup-epochs", "0", "--batch-size", "8"])
    assert result.exit_code == 0, result.output
    for label in ("constant velocity", "scratch", "pretrain + finetune", "minADE6", "minFDE6", "MR6"):
        assert label in result.stdout  # the result table is the command's result: stdout
    assert "epoch 1/1" not in result.stdout  # progress is on stderr
    results = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in results["rows"]] == ["constant velocity", "scratch", "pretrain + finetune"]
    assert results["transfer"]["loaded_count"] > 0
    assert sorted(r[0] for r in rows(db, "select name from train_runs")) == ["exp-finetune", "exp-pretrain",
                                                                           "exp-scratch"]


def _error_line(result) -> str:
    """The one `error:` line of a failed command, the last on stderr (progress may precede it)."""
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and result.stderr.rstrip().endswith(lines[0]), result.stderr
    assert "Traceback" not in result.output and result.stdout == ""
    return lines[0]


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="needs a machine without CUDA")
def test_a_device_this_machine_lacks_is_one_line(db: Path, tmp_path: Path) -> None:
    line = _error_line(runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(tmp_path / "gpu"), *TINY,
                                           "--device", "cuda"]))
    assert "--device cuda: no CUDA GPU is usable on this machine; use --device cpu" in line
    assert not (tmp_path / ".gpu.partial").exists()
    from fmae_eval.errors import FmaeError
    from tests.trainers.helpers import tiny_config
    from trainers.training import train

    with pytest.raises(FmaeError, match="--device tpu: not a device; use auto, cpu or cuda"):
        train(tiny_config(db, tmp_path / "tpu", device="tpu"), reader=random_reader)


def _interrupted_run(db: Path, out: Path, monkeypatch: pytest.MonkeyPatch):
    """`fmae train scratch` stopped by Ctrl-C in its second epoch (the first committed); its arguments and result."""
    import trainers.training

    real = trainers.training._train_epoch

    def ctrl_c_in_epoch_2(*args, **kwargs):
        if args[6] == 1:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    args = ["train", "scratch", "--db", str(db), "--out", str(out), *TINY, "--epochs", "2"]
    with monkeypatch.context() as patch:
        patch.setattr(trainers.training, "_train_epoch", ctrl_c_in_epoch_2)
        result = runner.invoke(app, args)
    assert result.exit_code == 130, result.output
    assert (out.parent / f".{out.name}.partial" / "state.pt").exists()
    return args, result


def test_resume_names_each_differing_setting_with_both_values(db: Path, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    args, _ = _interrupted_run(db, tmp_path / "run", monkeypatch)
    line = _error_line(runner.invoke(app, [*args, "--resume", "--seed", "7", "--lr", "0.002"]))
    assert "--resume needs the same settings as the run it continues; these differ: " in line
    assert "recipe.lr (0.001 in the run, 0.002 now); seed (0 in the run, 7 now)" in line
    assert runner.invoke(app, [*args, "--resume"]).exit_code == 0


@pytest.mark.parametrize(("text", "reason"), [("{not json", "not valid JSON"), ("[]", "has no resume_key object")])
def test_resume_with_a_damaged_config_json_is_one_line(db: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      text: str, reason: str) -> None:
    out = tmp_path / "run"
    args, _ = _interrupted_run(db, out, monkeypatch)
    config = tmp_path / ".run.partial" / "config.json"
    config.write_text(text)
    line = _error_line(runner.invoke(app, [*args, "--resume"]))
    assert f"{config}: " in line and reason in line and "restore the file, or delete" in line
    assert (tmp_path / ".run.partial" / "state.pt").exists()  # refused, nothing removed


def test_ctrl_c_says_in_one_line_what_is_kept(db: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _, result = _interrupted_run(db, tmp_path / "run", monkeypatch)
    assert (f"interrupted: the run is kept at {tmp_path / '.run.partial'} after epoch 1 of 2 (state.pt); continue it "
            "with the same command and --resume") in result.stderr.splitlines()


def test_sigterm_says_in_one_line_what_is_kept_and_the_run_resumes(db: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A scheduler's SIGTERM in the second epoch: exit 143, the line saying what is kept, then --resume ends it."""
    import os
    import signal

    import trainers.training

    real = trainers.training._train_epoch

    def sigterm_in_epoch_2(*args, **kwargs):
        if args[6] == 1:
            # without the command's handler the signal would end this test process: fail instead
            assert callable(signal.getsignal(signal.SIGTERM)) and signal.getsignal(signal.SIGTERM) is not before
            os.kill(os.getpid(), signal.SIGTERM)  # the command's handler raises at the interpreter's next check
        return real(*args, **kwargs)

    out = tmp_path / "run"
    args = ["train", "scratch", "--db", str(db), "--out", str(out), *TINY, "--epochs", "2"]
    before = signal.getsignal(signal.SIGTERM)
    with monkeypatch.context() as patch:
        patch.setattr(trainers.training, "_train_epoch", sigterm_in_epoch_2)
        result = runner.invoke(app, args)
    assert signal.getsignal(signal.SIGTERM) is before  # restored
    assert result.exit_code == 143, result.output
    assert (f"stopped by SIGTERM: the run is kept at {tmp_path / '.run.partial'} after epoch 1 of 2 (state.pt); "
            "continue it with the same command and --resume") in result.stderr.splitlines()
    resumed = runner.invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert (out / "last.ckpt").exists()


def test_training_semantics_options_are_recorded(db: Path, tmp_path: Path) -> None:
    from fmae_eval.models import read_checkpoint

    out = tmp_path / "mae"
    result = runner.invoke(app, ["train", "pretrain", "--db", str(db), "--out", str(out), "--epochs", "1", *TINY,
                                 "--bn-real-lanes-only", "--mae-exclude-padding"])
    assert result.exit_code == 0, result.output
    config = read_checkpoint(out / "last.ckpt").info.model_config
    assert config.encoder.bn_real_lanes_only and config.mae_exclude_padding
    [(stored,)] = rows(db, "select config from train_runs")
    model = json.loads(stored)["model"]
    assert model["encoder"]["bn_real_lanes_only"] is True and model["mae_exclude_padding"] is True

    plain = tmp_path / "scratch"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(plain), "--epochs", "1", *TINY])
    assert result.exit_code == 0, result.output
    config = read_checkpoint(plain / "last.ckpt").info.model_config
    assert config.encoder.bn_real_lanes_only is False  # the paper's code by default

    tuned = tmp_path / "ft"
    result = runner.invoke(app, ["train", "finetune", "--db", str(db), "--out", str(tuned), "--epochs", "1",
                                 "--batch-size", "8", "--warmup-epochs", "0", "--init", str(out / "last.ckpt")])
    assert result.exit_code == 0, result.output
    assert read_checkpoint(tuned / "last.ckpt").info.model_config.encoder.bn_real_lanes_only is False


def test_finetune_reads_the_init_checkpoint_once(db: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    from fmae_eval.models import PretrainModel
    from fmae_eval.models.sizes import pretrain_config

    model = PretrainModel(pretrain_config("tiny"))
    init = save_checkpoint(tmp_path / "mae.ckpt", model, "pretrain", model.config, None)
    reads = []
    load = torch.load

    def is_init(f) -> bool:  # a path, or a file opened on it (checkpoints are read through open_regular)
        if isinstance(f, (str, Path)):
            return Path(f).resolve() == init.resolve()
        status, wanted = os.fstat(f.fileno()), os.stat(init)
        return (status.st_dev, status.st_ino) == (wanted.st_dev, wanted.st_ino)

    def counting_load(f, *args, **kwargs):
        if is_init(f):
            reads.append(f)
        return load(f, *args, **kwargs)

    monkeypatch.setattr(torch, "load", counting_load)
    out = tmp_path / "ft"
    result = runner.invoke(app, ["train", "finetune", "--db", str(db), "--out", str(out), "--epochs", "1",
                                 "--batch-size", "8", "--warmup-epochs", "0", "--init", str(init)])
    assert result.exit_code == 0, result.output
    assert len(reads) == 1
    report = json.loads((out / "transfer.json").read_text())
    assert report["checkpoint"] == str(init) and report["format"] == "fmae" and report["loaded_count"] > 0


@pytest.mark.parametrize("flag", [[], ["--reference-step"]])
def test_training_and_validation_take_the_fast_path_unless_told(db: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  flag: list[str]) -> None:
    import trainers.training

    built = []
    original = trainers.training.build_model

    def capture(config):
        built.append(original(config))
        return built[-1]

    stepped = []  # the models whose training steps go through the fast path
    seam = trainers.training.fast.training_forward

    def fast_path(model):
        stepped.append(model)
        return seam(model)

    validated = []  # the models validated through their fast eval path
    eval_seam = trainers.training.fast.evaluation_forward

    def fast_eval(model):
        validated.append(model)
        return eval_seam(model)

    monkeypatch.setattr(trainers.training, "build_model", capture)
    monkeypatch.setattr(trainers.training.fast, "training_forward", fast_path)
    monkeypatch.setattr(trainers.training.fast, "evaluation_forward", fast_eval)
    out = tmp_path / "run"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(out), "--epochs", "1", *TINY, *flag])
    assert result.exit_code == 0, result.output
    assert [any(m is s for s in stepped) for m in built] == [not flag]
    assert [any(m is v for v in validated) for m in built] == [not flag]
    [(stored,)] = rows(db, "select config from train_runs")
    assert json.loads(stored)["reference_step"] is bool(flag)


def test_markup_in_a_where_clause_is_printed_verbatim(db: Path, tmp_path: Path) -> None:
    """The scenario selections' descriptions (the user's --where text) reach rich as data, not markup."""
    out = tmp_path / "markup"
    where = "city <> '[/u]'"
    result = runner.invoke(app, ["train", "scratch", "--db", str(db), "--out", str(out), "--epochs", "1", *TINY,
                                 "--where", where])
    assert result.exit_code == 0, (result.output, result.exception)
    assert where in result.output


def test_finetune_records_a_relative_init_as_an_absolute_path(db: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """train_runs.init_checkpoint names the file as best_checkpoint / last_checkpoint do (absolute), so the
    figures find the pre-training a fine-tuning came from wherever the command is run from."""
    from fmae_eval.models import PretrainModel
    from fmae_eval.models.sizes import pretrain_config

    model = PretrainModel(pretrain_config("tiny"))
    init = save_checkpoint(tmp_path / "pre" / "mae.ckpt", model, "pretrain", model.config, None)
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["train", "finetune", "--db", str(db), "--out", str(tmp_path / "ft"), "--epochs", "1",
                                 "--batch-size", "8", "--warmup-epochs", "0", "--init", "pre/mae.ckpt"])
    assert result.exit_code == 0, result.output
    assert rows(db, "select init_checkpoint from train_runs where name = 'ft'") == [(str(init.resolve()),)]
