"""One front door: the commands moved behind `fmae_eval.api` keep their checks when called from Python,
and `fmae check --help` asks the API for its list only when the help is shown."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fmae_eval import api
from fmae_eval.check import descriptions
from fmae_eval.cli import app
from fmae_eval.errors import FmaeError
from fmae_eval.stopping import WorkStopped

runner = CliRunner()


def test_check_help_lists_every_check_and_the_command_list_does_not_import_them() -> None:
    result = runner.invoke(app, ["check", "--help"], env={"COLUMNS": "400"})
    assert result.exit_code == 0, result.output
    assert [name for name, _ in api.check_descriptions()] == [name for name, _ in descriptions()]
    assert all(f"{name}:" in result.output for name, _ in descriptions())
    code = ("import sys; from typer.testing import CliRunner; from fmae_eval.cli import app; "
            "r = CliRunner().invoke(app, ['--help']); "
            "print(r.exit_code, 'Verify the invariants' in r.output, 'fmae_eval.check' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["0", "True", "False"]


def test_the_report_refuses_an_out_that_is_not_html(tmp_path: Path) -> None:
    with pytest.raises(FmaeError, match="ending in .html"):
        api.report(tmp_path / "f.duckdb", ["cv"], tmp_path / "report.pdf")


def test_training_config_turns_what_the_configs_refuse_into_usage_errors(tmp_path: Path) -> None:
    with pytest.raises(FmaeError, match="--size huge"):
        api.training_config("pretrain", tmp_path / "f.duckdb", tmp_path / "run", size="huge")
    with pytest.raises(FmaeError, match=r"history_mask_ratio must be in \[0, 1\]"):
        api.training_config("pretrain", tmp_path / "f.duckdb", tmp_path / "run", size="tiny",
                            settings={"history-mask-ratio": "1.5"})
    config = api.training_config("scratch", tmp_path / "f.duckdb", tmp_path / "run", size="tiny", epochs=2,
                                 settings={"num-modes": 3})
    assert (config.model.num_modes, config.recipe.warmup_epochs, config.run_name) == (3, 2, "run")


def test_the_stopped_work_of_ingest_and_features_is_one_exception() -> None:
    from fmae_eval.features.cache import FeatureBuildStopped
    from fmae_eval.ingest.loop import IngestStopped

    for stopped in (IngestStopped("kept 3", 130), FeatureBuildStopped("kept 2", 143)):
        assert isinstance(stopped, WorkStopped) and not isinstance(stopped, FmaeError)
        assert stopped.exit_code in (130, 143)
