"""TensorBoard curves (iarl/board.py): what a role writes reads back with tensorboard's own reader, under the
frames trained that versions.jsonl gives each version."""

from __future__ import annotations

import json
import math

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from iarl.board import Board, frames_at


def test_two_roles_write_one_run_folder_that_reads_back_as_one_run(tmp_path) -> None:
    learner, evaluator = Board(tmp_path, "learner"), Board(tmp_path, "evaluator")
    for version, frames in ((1, 2000), (2, 4100)):
        learner.scalars(
            "train", {"kl": 0.01 * version, "sigma": 1.3, "note": "text", "bad": math.nan}, frames
        )
    evaluator.scalars("eval", {"ir": 0.05}, 4100)
    learner.close()
    evaluator.close()
    board = EventAccumulator(str(tmp_path))
    board.Reload()
    assert set(board.Tags()["scalars"]) == {"train/kl", "train/sigma", "eval/ir"}  # no text, no NaN
    assert [(e.step, round(e.value, 6)) for e in board.Scalars("train/kl")] == [(2000, 0.01), (4100, 0.02)]
    assert [e.step for e in board.Scalars("eval/ir")] == [4100]


def test_a_tested_version_is_placed_at_the_frames_the_learner_trained_it_with(tmp_path) -> None:
    path = tmp_path / "versions.jsonl"
    path.write_text("\n".join(json.dumps({"version": v, "frames": 2000 * v + 7}) for v in (1, 2, 3)) + "\n")
    assert frames_at(path, 2) == 4007
    assert frames_at(path, 0) == 0  # the initial weights: nothing trained yet
    assert frames_at(path, 9) is None  # not (yet) written: the evaluator keys it by version instead
    assert frames_at(tmp_path / "absent.jsonl", 1) is None
