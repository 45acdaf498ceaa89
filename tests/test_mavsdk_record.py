"""`iarl actor --backend mavsdk --record` (issue 32, "Recording"): a pilot flying alone (`iarl sitl --pilot fly`:
pi_ref's a_ref on the sticks, never handing over) is recorded step by step with g = 1 and its sticks as a_ref,
the actor commanding nothing, and the learner keeps the steps in its dataset of real flights."""

from __future__ import annotations

import numpy as np
import pytest
from cluster_util import wait_for
from mavsdk_util import check_alive, mavsdk_cluster, mode_events, read_record, setpoints, start_flight

from iarl import dataset

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    yield from mavsdk_cluster(tmp_path_factory)


def test_a_pilot_flying_alone_is_recorded_as_expert_data_and_the_actor_never_commands(cluster) -> None:
    f = start_flight(
        cluster, "pilot0",
        ["--scene", "0", "--armed", "--start-mode", "ALTCTL", "--pilot", "fly"],
        ["--record", "--max-learner-gap", "0"],
    )  # fmt: skip
    tap = cluster["tap"]

    def recorded():
        check_alive(f["sitl"], f["actor"])
        chunks = tap.of("pilot0")
        return chunks if sum(len(c) for c in chunks) >= 100 else None

    chunks = wait_for(recorded, 150, "100 recorded steps of the pilot's flight", [f["sitl"], f["actor"]])
    g = np.concatenate([c.g for c in chunks])
    a_ref = np.concatenate([c.a_ref for c in chunks])
    action = np.concatenate([c.action for c in chunks])
    assert g.all()  # every step is the pilot's
    assert np.array_equal(action, a_ref) and np.abs(a_ref).max() > 0.05  # the sticks, and they moved
    rec = read_record(f["record"])
    sticks = np.array([e["a_ref_rc"] for e in rec if e["type"] == "stick"])
    moved = [a for a in a_ref if a.any()]
    assert len(moved) >= len(a_ref) - 2
    for a in moved:  # each label is a stick position the pilot set (read back through RC_CHANNELS)
        assert np.abs(sticks - a).max(axis=1).min() < 1e-4
    # the actor took nothing: no setpoint, no mode command, no arming
    assert setpoints(rec) == []
    assert not [e for e in mode_events(rec) if e["by"] == "command"]
    assert not [e for e in rec if e["type"] == "arm" and e.get("by") == "command"]
    assert all(c.scenario == dataset.REAL_SCENARIO for c in chunks)

    # the learner keeps the recorded steps (its dataset of real flights, written at each iteration)
    folder = cluster["root"] / "learner" / "dataset"

    def archived():
        if not folder.is_dir() or not dataset.parts(folder):
            return None
        table = dataset.read_table([folder])
        rows = [r for r in table.column("actor").to_pylist() if r == "pilot0"]
        return table if len(rows) >= 100 else None

    table = wait_for(
        archived, 120, "the learner's dataset to hold the recording", [cluster["procs"]["learner"]]
    )
    mine = np.array(table.column("actor").to_pylist()) == "pilot0"
    assert table.column("g").to_numpy()[mine].all()
