"""The run's TorchRL logger, and its rewind to the checkpoint on resume.

An epoch logs its metrics, then checkpoints. A kill after the log and before the checkpoint's
rename (or part-way through the log) leaves the previous checkpoint, so the resumed run logs
that epoch again. :func:`rewind_logs` first takes back every value logged after the
checkpoint, so the logs and the checkpoint agree after a kill at any point:

- ``csv`` (the default; what ``report.py`` and ``plot.py`` read): every
  ``run_dir/scalars/**.csv`` keeps only its rows with ``step <= `` the checkpoint's step.
- ``tensorboard``: the writer reopens with ``purge_step = step + 1``, TensorBoard's own way to
  hide the events a crashed run wrote after its restart point.
- ``wandb``: a run's history is append-only, so the repeated epoch may show twice there.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from omegaconf import DictConfig, OmegaConf

if TYPE_CHECKING:  # torchrl is imported by the recipe after its MuJoCo check (utils.py)
    from torchrl.record.loggers import Logger

BACKENDS = ("csv", "tensorboard", "wandb")


def make_logger(cfg: DictConfig, run_dir: Path, state: dict | None) -> Logger:
    """A TorchRL logger writing under ``run_dir`` (CSV: ``run_dir/scalars/<name>.csv``)."""
    from torchrl.record.loggers import get_logger

    backend = cfg.logger.backend
    module = {"tensorboard": "tensorboard", "wandb": "wandb"}.get(backend)
    if module is not None:
        try:
            __import__(module)
        except ImportError as err:
            raise RuntimeError(
                f"logger={backend} needs the {module} package: pip install {module}"
            ) from err
    run_dir.mkdir(parents=True, exist_ok=True)
    if state is not None:
        state = {**state, "log_dir": str(run_dir.parent.absolute()), "exp_name": run_dir.name}
    kwargs = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = dict(
            offline=cfg.logger.offline,
            project=cfg.logger.project,
            config=OmegaConf.to_container(cfg, resolve=True),
        )
    return get_logger(
        backend,
        logger_name=str(run_dir.parent.absolute()),
        experiment_name=run_dir.name,
        state_dict=state,
        **kwargs,
    )


def rewind_logs(logger: Logger, backend: str, run_dir: Path, step: int) -> None:
    """Takes back what ``logger`` (of ``backend``, writing under ``run_dir``) logged after
    ``step``, the env step of the checkpoint a run resumes from. Call it before logging."""
    if backend == "csv":
        for path in sorted((Path(run_dir) / "scalars").rglob("*.csv")):
            truncate_csv(path, step)
    elif backend == "tensorboard":
        from torch.utils.tensorboard import SummaryWriter

        log_dir = logger.experiment.log_dir
        logger.experiment.close()
        logger.experiment = SummaryWriter(log_dir=log_dir, purge_step=step + 1)
    elif backend == "wandb":
        warnings.warn(
            f"resume: wandb's history is append-only, so values a killed run logged after env "
            f"step {step} (its checkpoint) stay, and the resumed run logs them again; the CSV "
            "and TensorBoard loggers take them back.",
            stacklevel=2,
        )
    else:
        raise ValueError(f"logger.backend={backend!r}: expected one of {', '.join(BACKENDS)}.")


def truncate_csv(path: Path, step: int) -> None:
    """Keeps the rows ``step_k,value`` of ``path`` with ``step_k <= step`` (the file is
    replaced atomically, so a kill here leaves either the old or the new file)."""
    rows = path.read_text().splitlines(keepends=True)
    whole = rows[:-1] if rows and not rows[-1].endswith("\n") else rows  # a row cut by a kill
    kept = [row for row in whole if float(row.split(",", 1)[0]) <= step]
    if len(kept) == len(rows):
        return
    tmp = path.with_name(f"{path.name}.tmp")
    tmp.write_text("".join(kept))
    os.replace(tmp, path)
