"""iarl.bench.overlap: updates beside a test against updates alone, from a run folder's JSON lines."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from iarl.bench.overlap import main, overlap


def _write(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_an_update_overlapping_a_test_is_counted_beside_it_and_the_rest_alone(tmp_path: Path) -> None:
    _write(tmp_path / "eval.jsonl", [{"version": 0, "time": 100.0, "seconds": 30.0}])  # the test ran 70-100
    _write(
        tmp_path / "versions.jsonl",
        [
            {"version": 1, "time": 60.0, "update_s": 10.0, "samples_per_s": 900.0},  # 50-60: alone
            {"version": 2, "time": 80.0, "update_s": 15.0, "samples_per_s": 200.0},  # 65-80: beside
            {"version": 3, "time": 130.0, "update_s": 40.0, "samples_per_s": 300.0},  # 90-130: beside
            {"version": 4, "time": 150.0, "update_s": 10.0, "samples_per_s": 1100.0},  # 140-150: alone
        ],
    )
    r = overlap(tmp_path)
    assert (r["updates_beside_a_test"], r["updates_alone"]) == (2, 2)
    assert r["median_samples_per_s_beside_a_test"] == 250.0 and r["median_samples_per_s_alone"] == 1000.0
    assert r["beside_over_alone"] == pytest.approx(0.25)
    assert overlap(tmp_path, after=100.0)["updates_alone"] == 1  # only versions ending at or after 100


def test_a_folder_without_the_run_files_is_one_clear_error(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit):
        main([str(tmp_path)])
    assert "versions.jsonl does not exist" in capsys.readouterr().err
