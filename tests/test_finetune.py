"""A start-up policy from recorded flights (iarl/finetune.py, `iarl finetune`): pi_ref's flights (the simulated
pilot in control at every step, as a recorded pilot flight is) become a dataset, fine-tuning on it lowers the
label error on held-out episodes, and `iarl learner --init-from` starts from what it wrote."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from iarl import dataset
from iarl.config import ModelConfig
from iarl.expert.expert import Expert
from iarl.policy.model import PolicyRunner
from iarl.rollout import ChunkRecorder, run_episode
from iarl.sim import scenarios as scen
from iarl.sim.env import NavigationEnv

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def pilot_dataset(tmp_path_factory):
    """Six episodes flown by pi_ref on training scenes (g = 1, a_ref = its action), archived as the learner
    archives a real drone's chunks."""
    folder = tmp_path_factory.mktemp("flights") / "dataset"
    scenes = scen.subset(scen.generate(), "train")[:6]
    env = NavigationEnv(scenes=scenes)
    expert = Expert(mode="always", scenes=scen.generate())
    runner = PolicyRunner(ModelConfig(), "window")
    archive = dataset.Archive(folder, "all")
    for i, scene in enumerate(scenes):
        chunks: list = []
        rec = ChunkRecorder("pilot", i, 0, scene.index, chunks.append, seq_start=1000 * i)
        expert.reset(scene.index)
        run_episode(env, runner, expert.act, np.random.default_rng(i), scene=scene, recorder=rec)
        archive.add(chunks)
    archive.flush(0)
    env.close()
    return folder


def test_episodes_come_back_in_order_as_windows_with_their_context(pilot_dataset) -> None:
    from iarl.finetune import episode_chunks

    table = dataset.read_table([pilot_dataset])
    eps = episode_chunks(table)
    assert sum(len(c) for c in eps.chunks) == table.num_rows
    assert len(set(eps.episode_of)) == 6
    for c in eps.chunks:
        c.check()  # every window is a valid window-mode chunk
        assert len(c.context_depth) == min(c.t0, 24)
        assert c.g.all()  # the pilot flew every step


def test_finetune_lowers_the_held_out_label_error_and_the_learner_starts_from_it(
    pilot_dataset, tmp_path
) -> None:
    out = tmp_path / "startup.pt"
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", "finetune", "--data", str(pilot_dataset), "--out", str(out),
         "--epochs", "8", "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    result = json.loads(r.stdout)
    before, after = result["held_out_before"], result["held_out_after"]
    assert result["held_out_steps"] > 0 and before["labelled_steps"] > 0
    assert after["label_mse"] < 0.85 * before["label_mse"], result  # 8 epochs: 0.042 -> 0.033 here
    assert after["value_mse"] < before["value_mse"], result

    # the learner's --init-from: the fine-tuned nets, fresh optimizers and counters
    from iarl.algos import make_algorithm
    from iarl.finetune import initial_weights

    algo = make_algorithm("iarl", ModelConfig())
    loaded = initial_weights(algo, out)
    assert loaded["kind"] == "checkpoint" and loaded["value_norm"]
    untrained = make_algorithm("iarl", ModelConfig()).model.export_weights()
    tuned = algo.model.export_weights()
    assert any(not np.array_equal(tuned[k], untrained[k]) for k in untrained)  # the fine-tuned nets came in
    assert algo.iterations == 0 and algo.frames == 0  # and nothing else did


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--data", "nowhere"], "not a dataset folder"),
        (["--data", "{data}", "--holdout", "1.5"], "--holdout"),
        (["missing.pt", "--data", "{data}"], "not found"),
    ],
)
def test_bad_finetune_input_is_one_line_and_exit_2(pilot_dataset, tmp_path, argv, said) -> None:
    argv = [a.replace("{data}", str(pilot_dataset)) for a in argv]
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", "finetune", *argv, "--out", str(tmp_path / "x.pt")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
