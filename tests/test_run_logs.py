"""recipes/run_logs.py: on resume the logs are taken back to the checkpoint's step."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import run_logs  # noqa: E402


def logger_cfg(backend: str):
    return OmegaConf.create({"logger": {"backend": backend}})


def test_csv_keeps_the_rows_up_to_the_checkpoint_step(tmp_path):
    """Rows after the step go (a repeated epoch, a partly logged one), a row a kill cut short
    goes, rows up to and at the step stay byte for byte, in every nested metric file."""
    scalars = tmp_path / "run" / "scalars"
    (scalars / "test").mkdir(parents=True)
    (scalars / "test" / "success.csv").write_text("5000,0.1\n10000,0.3\n15000,0.7\n")
    (scalars / "progress.csv").write_text("5000,1.0\n10000,2.0\n15")  # cut mid-row by a kill
    (scalars / "early.csv").write_text("5000,0.25\n")
    logger = run_logs.make_logger(logger_cfg("csv"), tmp_path / "run", None)

    run_logs.rewind_logs(logger, "csv", tmp_path / "run", 10000)

    assert (scalars / "test" / "success.csv").read_text() == "5000,0.1\n10000,0.3\n"
    assert (scalars / "progress.csv").read_text() == "5000,1.0\n10000,2.0\n"
    assert (scalars / "early.csv").read_text() == "5000,0.25\n"
    assert not list(scalars.rglob("*.tmp"))
    logger.log_scalar("test/success", 0.5, step=15000)  # the resumed epoch appends after them
    assert (scalars / "test" / "success.csv").read_text() == "5000,0.1\n10000,0.3\n15000,0.5\n"


def test_tensorboard_hides_the_events_after_the_checkpoint_step(tmp_path):
    """A killed run logged step 3000 twice-to-be; after the rewind TensorBoard reads each step
    once, with the resumed run's value at 3000."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = tmp_path / "run"
    first = run_logs.make_logger(logger_cfg("tensorboard"), run_dir, None)
    for step, value in [(1000, 0.1), (2000, 0.2), (3000, 0.3)]:
        first.log_scalar("test/success", value, step=step)
    first.experiment.close()  # the kill

    resumed = run_logs.make_logger(logger_cfg("tensorboard"), run_dir, first.state_dict())
    run_logs.rewind_logs(resumed, "tensorboard", run_dir, 2000)
    resumed.log_scalar("test/success", 0.9, step=3000)
    resumed.experiment.close()

    events = EventAccumulator(str(run_dir))
    events.Reload()
    assert [(e.step, round(e.value, 6)) for e in events.Scalars("test/success")] == [
        (1000, 0.1),
        (2000, 0.2),
        (3000, 0.9),
    ]


def test_wandb_warns_and_an_unknown_backend_is_refused(tmp_path):
    with pytest.warns(UserWarning, match="append-only"):
        run_logs.rewind_logs(None, "wandb", tmp_path, 100)
    with pytest.raises(ValueError, match="logger.backend='mlflow'"):
        run_logs.rewind_logs(None, "mlflow", tmp_path, 100)
