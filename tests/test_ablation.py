"""`iarl ablate`: the single-process trainer writes one line per iteration, and its summary is exact."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from iarl.ablation import algo_overrides, summarize
from iarl.config import SimConfig


def test_summary_weights_ir_by_frames_flown_per_window(tmp_path) -> None:
    rows = [
        {
            "frames": 4000,
            "flown": 1000,
            "behaviour_ir": 0.10,
            "collisions": 1,
            "episodes": 4,
            "sigma": 1.3,
            "beta": 2,
            "imitation_loss_incoming": 0.9,
        },
        {
            "frames": 8000,
            "flown": 3000,
            "behaviour_ir": 0.02,
            "collisions": 0,
            "episodes": 4,
            "sigma": 1.2,
            "beta": 4,
            "imitation_loss_incoming": 0.5,
        },
        {
            "frames": 12000,
            "flown": 2000,
            "behaviour_ir": 0.05,
            "collisions": 0,
            "episodes": 2,
            "sigma": 1.1,
            "beta": 8,
        },
    ]
    path = tmp_path / "run.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    table = summarize([str(path)], 10_000).splitlines()
    # first window: (0.10 * 1000 + 0.02 * 3000) / 4000 = 0.040; 1 collision in 8 episodes; last sigma, beta;
    # the mean incoming imitation loss (0.9 + 0.5) / 2, and "-" where no line recorded one
    assert table[2] == "| 0-10,000 | 0.040, 12%, 1.20, 4, 0.70 |"
    assert table[3] == "| 10,000-20,000 | 0.050, 0%, 1.10, 8, - |"


def test_overrides_are_checked_against_the_config() -> None:
    assert algo_overrides(["alpha=10", "loss_mean=per_term", "normalize_values=false"]) == {
        "alpha": 10,
        "loss_mean": "per_term",
        "normalize_values": False,
    }
    with pytest.raises(SystemExit, match="FIELD one of AlgoConfig"):
        algo_overrides(["alpah=10"])
    assert algo_overrides(["intervention_penalty=25"], SimConfig, "--sim") == {"intervention_penalty": 25}
    with pytest.raises(SystemExit, match="--sim 'penalty=25'.*SimConfig"):
        algo_overrides(["penalty=25"], SimConfig, "--sim")


def test_one_iteration_writes_a_line_with_training_statistics(tmp_path, default_gate) -> None:
    out = tmp_path / "a.jsonl"
    argv = ["ablate", "--preset", "smoke", "--total-frames", "100", "--set", "iteration_frames=100"]
    argv += ["--sim", "max_steps=40", "--out", str(out)]  # the env takes --sim: no episode runs past 40 steps
    r = subprocess.run([sys.executable, "-m", "iarl.cli", *argv], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    (line,) = [json.loads(x) for x in out.read_text().splitlines()]
    assert line["version"] == 1 and line["frames"] >= 100  # whole episodes: at least the iteration's frames
    assert 0.0 <= line["behaviour_ir"] <= 1.0 and line["episodes"] >= 1
    assert line["flown"] <= 40 * line["episodes"], line
    assert line["trained"] == 1.0 and "sigma" in line and "intervened_frac" in line
