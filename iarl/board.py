"""TensorBoard event files in a run's folder, so `tensorboard --logdir runs/` (or `results/NAME`, one folder per
study pair) shows a run's curves beside the JSON-lines files it already keeps.

The learner writes its training statistics per version (`train/...`), the evaluator its tests per evaluated
version (`eval/...`); both are keyed by frames trained, the x-axis of the paper's figures, so methods and seeds
overlay. Each process writes its own event file (a suffix names the role) into the same folder: TensorBoard reads
the folder as one run. The writer is torch's (`torch.utils.tensorboard`), over the `tensorboard` package.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

log = logging.getLogger("iarl")


class Board:
    """Scalars of one role (`learner`, `evaluator`) into `run_dir`'s TensorBoard event file."""

    def __init__(self, run_dir: Path | str, role: str) -> None:
        from torch.utils.tensorboard import SummaryWriter

        Path(run_dir).mkdir(parents=True, exist_ok=True)
        # flush every 10 s at most: a run's curves show while it trains, at no cost to the update
        self._writer = SummaryWriter(log_dir=str(run_dir), filename_suffix=f".{role}", flush_secs=10)

    def scalars(self, prefix: str, values: Mapping[str, float], step: int) -> None:
        """`prefix/name` = value at `step` (frames trained) for every finite number in `values`."""
        for name, value in values.items():
            try:
                v = float(value)
            except (TypeError, ValueError):
                continue
            if v == v and abs(v) != float("inf"):  # NaN and inf would only break the axis
                self._writer.add_scalar(f"{prefix}/{name}", v, global_step=int(step))

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def open_board(run_dir: Path | str, role: str) -> Board | None:
    """A `Board`, or None (said once) where the folder cannot be written: the curves are a convenience, and a
    run does not stop for them."""
    try:
        return Board(run_dir, role)
    except OSError as e:
        log.warning("no TensorBoard curves for the %s: %s", role, e)
        return None


def frames_at(versions_path: Path | str, version: int) -> int | None:
    """Frames trained at `version`, from the learner's versions.jsonl beside the evaluator's eval.jsonl (the
    weights message carries the version only); None where the file does not say."""
    from iarl.report import read_jsonl

    for row in read_jsonl(Path(versions_path)):
        if row.get("version") == version and isinstance(row.get("frames"), int):
            return row["frames"]
    return 0 if version == 0 else None
