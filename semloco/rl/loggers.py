"""Where a training run's metrics go: ``metrics.csv`` always, and TorchRL's loggers (``--logger``).

``metrics.csv`` (one row per iteration, :data:`CSV_FIRST` then the rest sorted) is the run's own
record: ``python -m semloco.rl.curves`` draws it, ``--resume`` truncates it to the checkpoint's
iteration. Every row's finite numbers also go, at step ``env_steps_total``, to each logger chosen:

* ``csv``: :class:`torchrl.record.loggers.CSVLogger`, one ``step,value`` file per metric under
  ``DIR/csv/scalars/``;
* ``tensorboard``: :class:`torchrl.record.loggers.TensorboardLogger` in ``DIR/tb/``;
* ``wandb``: :class:`torchrl.record.loggers.WandbLogger` (``pip install 'semloco[wandb]'``), files in
  ``DIR/wandb/``; offline with ``WANDB_MODE=offline`` (``wandb sync`` uploads later), project
  ``WANDB_PROJECT`` (default ``semloco``); a resumed run logs to the same W&B run;
* ``mlflow``: :class:`torchrl.record.loggers.MLFlowLogger` (``pip install 'semloco[mlflow]'``),
  tracking URI ``MLFLOW_TRACKING_URI`` or the local database ``DIR/mlflow.db`` (no server needed;
  ``mlflow ui --backend-store-uri sqlite:///DIR/mlflow.db``).
"""

from __future__ import annotations

import csv
import importlib.util
import math
import os
from pathlib import Path

from torchrl.record.loggers import TensorboardLogger

LOGGERS = ("csv", "tensorboard", "wandb", "mlflow")
DEFAULT_LOGGERS = ("csv", "tensorboard")
_EXTRAS = {"wandb": "wandb", "mlflow": "mlflow"}
"""Logger → the module it needs (installed by the extra of the same name)."""
CSV_FIRST = ("stage", "iteration", "env_steps", "time_s", "episode_return", "episode_length", "fall_rate",
             "forward_velocity", "command_vx", "reward")
STEP_KEY = "env_steps_total"


def parse_loggers(text: str) -> tuple[str, ...]:
    """``"csv,tensorboard"`` → ``("csv", "tensorboard")``; ``ValueError`` naming ``--logger`` for an
    unknown, repeated or not installed logger. ``"none"`` logs to ``metrics.csv`` only."""
    names = tuple(n.strip().lower() for n in str(text).split(",") if n.strip())
    if names == ("none",):
        return ()
    if not names:
        raise ValueError(f"--logger: give one or more of {', '.join(LOGGERS)} (comma-separated), or none")
    for name in names:
        if name not in LOGGERS:
            raise ValueError(f"--logger: {name!r} is not one of {', '.join(LOGGERS)} (or none)")
        if name in _EXTRAS and importlib.util.find_spec(_EXTRAS[name]) is None:
            raise ValueError(f"--logger: {name} is not installed; pip install 'semloco[{name}]'")
    if len(set(names)) != len(names):
        raise ValueError(f"--logger: {text!r} names a logger twice")
    return names


class MetricsTable:
    """``metrics.csv``: the header is fixed by the first row; rows are appended and flushed.

    ``keep_rows`` (resuming): the file is first cut to its first ``keep_rows`` rows, those the
    checkpoint had logged, so iterations run again after a resume appear once.
    """

    def __init__(self, path: Path, keep_rows: int | None = None):
        self.path = Path(path)
        self.header: list[str] | None = None
        self.last_step: int | None = None
        if keep_rows is not None and self.path.exists():
            with open(self.path, newline="") as f:
                rows = list(csv.reader(f))
            if rows:
                self.header, body = rows[0], rows[1: 1 + keep_rows]
                tmp = self.path.with_name(self.path.name + ".tmp")
                with open(tmp, "w", newline="") as f:
                    csv.writer(f).writerows([self.header] + body)
                os.replace(tmp, self.path)
                if body and STEP_KEY in self.header:
                    self.last_step = int(float(body[-1][self.header.index(STEP_KEY)]))

    def write(self, row: dict) -> None:
        if self.header is None:
            self.header = list(CSV_FIRST) + sorted(k for k in row if k not in CSV_FIRST)
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(self.header)
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k, "")) for k in self.header])


def _fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def scalars(row: dict) -> dict[str, float]:
    """The finite numbers of a metrics row (what the loggers receive), ``iteration`` aside."""
    return {k: float(v) for k, v in row.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "iteration" and math.isfinite(v)}


class RunLog:
    """``metrics.csv`` plus the TorchRL loggers named in ``loggers``, fed the same metrics.

    Args:
        out: the run folder.
        loggers: names from :data:`LOGGERS`.
        keep_rows: when resuming, the iterations the checkpoint had logged (later rows, and later
            steps in the csv and TensorBoard loggers, are dropped).
        state: :meth:`state` of the run before the resume (the W&B run id).
    """

    def __init__(self, out: Path, loggers: tuple[str, ...] = DEFAULT_LOGGERS, *, keep_rows: int | None = None,
                 state: dict | None = None):
        out = Path(out)
        self.table = MetricsTable(out / "metrics.csv", keep_rows)
        purge = None if keep_rows is None else (0 if self.table.last_step is None else self.table.last_step + 1)
        self.backends: dict[str, object] = {}
        for name in loggers:
            self.backends[name] = _make_logger(name, out, purge, (state or {}).get(name, {}))

    def write(self, row: dict) -> None:
        self.table.write(row)
        values = scalars(row)
        step = int(row[STEP_KEY]) if STEP_KEY in row else int(row["env_steps"])
        for backend in self.backends.values():
            backend.log_metrics(values, step=step)

    def state(self) -> dict:
        """What a resumed run needs to log to the same place (plain data, for the checkpoint)."""
        wandb = self.backends.get("wandb")
        return {"wandb": {"id": wandb.experiment.id}} if wandb is not None else {}

    def close(self) -> None:
        for name, backend in self.backends.items():
            backend.close()
            if name == "mlflow":  # TorchRL's close leaves MLflow's active run open
                import mlflow

                mlflow.end_run()
        self.backends = {}


def _make_logger(name: str, out: Path, purge_step: int | None, state: dict):
    if name == "csv":
        from torchrl.record.loggers import CSVLogger

        if purge_step is not None:
            _truncate_scalar_files(out / "csv" / "scalars", purge_step)
        return CSVLogger("csv", log_dir=str(out))
    if name == "tensorboard":
        return ResumableTensorboardLogger("tb", str(out), purge_step)
    if name == "wandb":
        from torchrl.record.loggers import WandbLogger

        return WandbLogger(out.resolve().name, save_dir=str(out), id=state.get("id"),
                           project=os.environ.get("WANDB_PROJECT", "semloco"),
                           offline=os.environ.get("WANDB_MODE") == "offline", log_env_packages=False)
    if name == "mlflow":
        from torchrl.record.loggers import MLFlowLogger

        uri = os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{(out / 'mlflow.db').resolve()}"
        return MLFlowLogger(out.resolve().name, tracking_uri=uri,
                            artifact_location=(out / "mlartifacts").resolve().as_uri())
    raise ValueError(f"--logger: {name!r} is not one of {', '.join(LOGGERS)}")


def _truncate_scalar_files(folder: Path, purge_step: int) -> None:
    """Drop the lines of step >= ``purge_step`` from TorchRL's per-metric CSV files."""
    for path in folder.rglob("*.csv"):
        lines = path.read_text().splitlines()
        kept = [ln for ln in lines if ln and float(ln.split(",", 1)[0]) < purge_step]
        if len(kept) != len(lines):
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text("".join(ln + "\n" for ln in kept))
            os.replace(tmp, path)


class ResumableTensorboardLogger(TensorboardLogger):
    """TorchRL's TensorBoard logger with ``purge_step``: after a resume, TensorBoard hides the
    events the interrupted run had written past the checkpoint."""

    def __init__(self, exp_name: str, log_dir: str, purge_step: int | None = None):
        self._purge_step = purge_step
        super().__init__(exp_name, log_dir)

    def _create_experiment(self):
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=self._purge_step)
