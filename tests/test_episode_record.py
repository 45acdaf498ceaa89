"""The training-episode record: the `episode` message, the learner's `episodes.jsonl`, and the report's
"while training" figures against hand-computed numbers (no network; the live path is in test_cluster.py)."""

from __future__ import annotations

import json

import msgpack
import pytest

from iarl import report
from iarl.wire import codec, keys
from iarl.wire.codec import EpisodeEnd, WireError, decode_episode, encode_episode
from services.learner import episodes as episodes_mod
from services.learner.episodes import RECENT_PER_ACTOR, EpisodeRecord

RUN = "rec"


def _episode(**kw) -> EpisodeEnd:
    base = dict(
        actor="actor0",
        episode=1_700_000_000_000_000,
        version=12,
        scenario=37,
        steps=250,
        interventions=9,
        collision=True,
        success=False,
        kept=False,
        reward=-31.25,
    )
    return EpisodeEnd(**(base | kw))


def _raw(e: EpisodeEnd) -> dict:
    return msgpack.unpackb(encode_episode(e), raw=False)


def _reason(data: bytes, **kw) -> str:
    with pytest.raises(WireError) as info:
        decode_episode(data, **kw)
    assert info.value.reason in codec.REASONS
    return info.value.reason


def test_episode_round_trip() -> None:
    e = _episode()
    assert decode_episode(encode_episode(e)) == e
    assert decode_episode(encode_episode(_episode(scenario=-1, collision=False, kept=True))).kept is True
    assert e.intervention_rate == pytest.approx(9 / 250)
    row = e.as_row()
    assert row["collision"] == 1 and row["kept"] == 0 and row["reward"] == -31.25 and row["actor"] == "actor0"


def test_episode_rejections() -> None:
    good = _raw(_episode())
    assert _reason(encode_episode(_episode()), expect_actor="actor1") == "bad_value"  # not its key's actor
    assert (
        _reason(msgpack.packb(good | {"interventions": 251})) == "bad_value"
    )  # more expert steps than steps
    assert _reason(msgpack.packb(good | {"collision": 2})) == "bad_value"
    assert _reason(msgpack.packb(good | {"collision": True})) == "bad_value"  # an int 0/1, not a bool
    assert _reason(msgpack.packb(good | {"reward": float("nan")})) == "non_finite"
    assert _reason(msgpack.packb(good | {"steps": -1})) == "bad_value"
    assert _reason(msgpack.packb(good | {"extra": 1})) == "unknown_field"
    assert _reason(msgpack.packb({k: v for k, v in good.items() if k != "kept"})) == "missing_field"
    assert _reason(msgpack.packb(good | {"v": 2})) == "bad_version"
    assert _reason(b"\xc1") == "not_msgpack"
    assert _reason(b"\x00" * (codec.MAX_BYTES["episode"] + 1)) == "oversized"
    with pytest.raises(ValueError):
        encode_episode(_episode(interventions=300))
    with pytest.raises(ValueError):
        encode_episode(_episode(actor="a/b"))


def test_record_appends_accepted_episodes_and_counts_the_rest(tmp_path) -> None:
    rejected: list[str] = []
    seen: list[EpisodeEnd] = []
    path = tmp_path / "episodes.jsonl"
    rec = EpisodeRecord(RUN, path, lambda reason, detail: rejected.append(reason), on_recorded=seen.append)
    key0 = keys.episode(RUN, "actor0")
    first = _episode()
    assert rec.offer(encode_episode(first), key0, frames=4000) == first
    assert rec.offer(encode_episode(first), key0, frames=4100) is None  # the same episode again
    assert (
        rec.offer(encode_episode(_episode()), keys.episode(RUN, "actor1"), frames=4100) is None
    )  # wrong key
    assert (
        rec.offer(encode_episode(_episode()), keys.traj(RUN, "actor0"), frames=4100) is None
    )  # not episode/*
    assert rec.offer(encode_episode(_episode()), keys.episode("other", "actor0"), frames=4100) is None
    second = _episode(episode=first.episode + 1, collision=False, kept=True, interventions=0)
    assert rec.offer(encode_episode(second), key0, frames=4250) == second
    assert rejected == ["duplicate", "bad_value", "bad_value", "bad_value"]
    assert seen == [first, second] and rec.recorded == 2
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["frames"] for r in rows] == [4000, 4250]
    assert [r["collision"] for r in rows] == [1, 0] and [r["kept"] for r in rows] == [0, 1]
    assert rows[0]["steps"] == 250 and rows[0]["interventions"] == 9 and rows[0]["time"] > 1.7e9
    # a restarted learner appends: the record of a resumed run is one file
    again = EpisodeRecord(RUN, path, lambda *a: None)
    again.offer(encode_episode(_episode(episode=5)), key0, frames=5000)
    assert len(path.read_text().splitlines()) == 3


def test_record_makes_its_folder_and_survives_a_folder_it_cannot_write(tmp_path) -> None:
    key = keys.episode(RUN, "actor0")
    fresh = EpisodeRecord(RUN, tmp_path / "run" / "episodes.jsonl", lambda *a: None)  # no run folder yet
    assert fresh.offer(encode_episode(_episode()), key, frames=1) is not None
    assert len((tmp_path / "run" / "episodes.jsonl").read_text().splitlines()) == 1
    (tmp_path / "file").write_text("")
    broken = EpisodeRecord(RUN, tmp_path / "file" / "episodes.jsonl", lambda *a: None)  # under a plain file
    assert broken.offer(encode_episode(_episode()), key, frames=1) is not None  # still counted
    assert broken.write_failures == 1 and broken.recorded == 1


def test_record_remembers_a_bounded_number_of_episode_ids(tmp_path) -> None:
    rec = EpisodeRecord(RUN, tmp_path / "e.jsonl", lambda *a: None)
    key = keys.episode(RUN, "actor0")
    for i in range(RECENT_PER_ACTOR + 10):
        assert rec.offer(encode_episode(_episode(episode=i)), key, frames=i) is not None
    order, seen = rec._recent["actor0"]
    assert len(order) == len(seen) == RECENT_PER_ACTOR
    assert rec.offer(encode_episode(_episode(episode=RECENT_PER_ACTOR + 9)), key, frames=0) is None


def test_record_refuses_actors_past_its_bound(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(episodes_mod, "MAX_ACTORS", 2)
    rejected: list[str] = []
    rec = EpisodeRecord(RUN, tmp_path / "e.jsonl", lambda reason, detail: rejected.append(reason))
    for actor in ("a0", "a1", "a2"):
        rec.offer(encode_episode(_episode(actor=actor)), keys.episode(RUN, actor), frames=0)
    assert rec.recorded == 2 and rejected == ["unknown_actor"]
    assert rec.offer(encode_episode(_episode(actor="a0", episode=9)), keys.episode(RUN, "a0"), frames=0)


def _pair(root, name: str, episodes: list[dict] | None) -> None:
    d = root / name
    d.mkdir()
    (d / "eval.jsonl").write_text(
        "".join(
            json.dumps({"version": v, "ir": 0.1, "collision_rate_nt": 0.0, "r_nt": 1.0, "r_iat": 1.0}) + "\n"
            for v in (1, 2)
        )
    )
    (d / "versions.jsonl").write_text('{"version": 2, "frames": 2000}\n')
    (d / "done.json").write_text('{"frames": 2000}')
    if episodes is not None:
        (d / "episodes.jsonl").write_text(
            "".join(json.dumps(e) + "\n" for e in episodes) + '{"cut by a kill'  # a torn last line is skipped
        )


def _rows(spec: list[tuple[int, int, int]]) -> list[dict]:
    return [{"steps": s, "interventions": i, "collision": c} for s, i, c in spec]


def test_report_adds_up_training_episodes_per_seed_and_over_seeds(tmp_path) -> None:
    # seed 0: 4 episodes, 1 collided, 1000 steps, 50 under the expert; seed 1: 2 episodes, both collided,
    # 400 steps, 0 under the expert; seed 2 ran before the record existed
    _pair(tmp_path, "iarl-s0", _rows([(400, 20, 0), (300, 30, 1), (200, 0, 0), (100, 0, 0)]))
    _pair(tmp_path, "iarl-s1", _rows([(150, 0, 1), (250, 0, 1)]))
    _pair(tmp_path, "iarl-s2", None)
    _pair(tmp_path, "ppo-s0", None)
    pairs = report.load_study(tmp_path)
    by_name = {f"{p.algo}-s{p.seed}": p for p in pairs}
    assert by_name["iarl-s0"].training == {
        "episodes": 4,
        "collisions": 1,
        "steps": 1000,
        "interventions": 50,
        "collision_rate": 0.25,
        "ir": 0.05,
        "collisions_per_100k_steps": 100.0,
    }
    assert by_name["iarl-s2"].training is None
    summary = report.summarize(pairs)
    t = summary["iarl"]["training"]
    assert t["seeds"] == [0, 1] and t["episodes"] == [4, 2] and t["collisions"] == [1, 2]
    assert t["collision_rate"] == {"mean": 0.625, "min": 0.25, "max": 1.0, "n": 2}
    assert t["ir"]["mean"] == pytest.approx(0.025) and t["ir"]["max"] == pytest.approx(0.05)
    assert t["collisions_per_100k_steps"]["max"] == pytest.approx(500.0)
    assert "training" not in summary["ppo"]
    table = report.table_markdown(summary)
    row = next(line for line in table.splitlines() if line.startswith("| Episodes crashed while training"))
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    labels = [c.strip() for c in table.splitlines()[0].strip("|").split("|")][1:]
    got = dict(zip(labels, cells, strict=True))
    assert got[report.PAPER_LABELS["iarl"]] == "62.5% [25.0%, 100.0%] (seeds 0,1)"
    assert got[report.PAPER_LABELS["ppo"]] == "-"
    ir_row = next(line for line in table.splitlines() if line.startswith("| IR while training"))
    ir_cells = dict(zip(labels, [c.strip() for c in ir_row.strip("|").split("|")][1:], strict=True))
    assert ir_cells[report.PAPER_LABELS["iarl"]] == "2.5% [0.0%, 5.0%] (seeds 0,1)"
    single = report.summarize([by_name["iarl-s0"]])
    assert report._fmt_training(single["iarl"]["training"]) == "1 of 4 (25.0%) (seed 0)"


class _Count:
    def __init__(self) -> None:
        self.n = 0

    def inc(self, k: int = 1) -> None:
        self.n += k

    def set(self, v) -> None:
        self.n = v


def test_a_real_drones_episodes_report_how_they_ended() -> None:
    """The MAVSDK actor's Episodes tell `on_end` each episode's end: its goal as success, never a dropped one."""
    import argparse
    from types import SimpleNamespace

    from services.actor.mavsdk_episodes import REAL_SCENARIO, Episodes

    ended: list[EpisodeEnd] = []
    args = argparse.Namespace(actor="drone0", seed=0, goal=(30.0, 0.0))
    runner = SimpleNamespace(reset=lambda: None)
    watcher = SimpleNamespace(take_newer=lambda version: None)
    m = {name: _Count() for name in ("episodes", "frames", "interventions", "version")}
    eps = Episodes(args, runner, watcher, 7, m, emit=lambda chunk: None, on_end=ended.append)
    eps.new(frame=None, goal=(30.0, 0.0))
    first_id = eps.episode.recorder.episode
    eps._ended(eps.episode, "goal")  # what step() does when the drone reaches its goal
    eps.new(frame=None, goal=(30.0, 0.0))
    eps.end("the pilot switched to ALTCTL", snap=None)  # no open step: nothing to close
    assert [(e.success, e.collision, e.kept) for e in ended] == [(True, False, True), (False, False, True)]
    assert [e.episode for e in ended] == [first_id, first_id + 1]
    assert all(e.actor == "drone0" and e.scenario == REAL_SCENARIO and e.version == 7 for e in ended)
    assert m["episodes"].n == 2
    # what the uplink sends is a valid message of its schema
    assert decode_episode(encode_episode(ended[0]), expect_actor="drone0") == ended[0]


def test_sl_training_ir_says_the_expert_flies_every_step(tmp_path) -> None:
    # SL's actors fly pi_ref on every step, so its training IR is 1 by construction: the table says so
    # instead of printing 100%, while its crash count is reported as for any other method
    _pair(tmp_path, "sl-s0", _rows([(300, 300, 0), (200, 200, 1)]))
    _pair(tmp_path, "iarl-s0", _rows([(400, 20, 0)]))
    table = report.table_markdown(report.summarize(report.load_study(tmp_path)))
    labels = [c.strip() for c in table.splitlines()[0].strip("|").split("|")][1:]

    def cells(prefix: str) -> dict[str, str]:
        row = next(line for line in table.splitlines() if line.startswith(prefix))
        return dict(zip(labels, [c.strip() for c in row.strip("|").split("|")][1:], strict=True))

    assert cells("| IR while training")[report.PAPER_LABELS["sl"]] == "pi_ref flies every step"
    assert cells("| IR while training")[report.PAPER_LABELS["iarl"]] == "5.0% (seed 0)"
    assert cells("| Episodes crashed while training")[report.PAPER_LABELS["sl"]] == "1 of 2 (50.0%) (seed 0)"


def test_training_safety_figure_is_written_for_recorded_pairs_only(tmp_path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    _pair(tmp_path, "ppo-s0", None)
    assert report.figure_training_safety(report.load_study(tmp_path), out) is None  # nothing recorded
    rows = [
        {"steps": 200, "interventions": 10 * (i % 3), "collision": int(i % 4 == 0), "frames": 500 * i}
        for i in range(1, 120)
    ]
    _pair(tmp_path, "iarl-s0", rows)
    _pair(tmp_path, "dagger-s1", [r | {"interventions": 0} for r in rows])
    _pair(tmp_path, "sl-s0", [r | {"interventions": r["steps"]} for r in rows])  # crashes only, no IR line
    path = report.figure_training_safety(report.load_study(tmp_path), out)
    assert path == out / "figure5_training_safety.png"
    assert path.stat().st_size > 10_000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_training_ir_bins_share_per_bin_and_merge_a_short_last_bin() -> None:
    def ep(frames: int, steps: int, interventions: int) -> dict:
        return {"frames": frames, "steps": steps, "interventions": interventions}

    rows = [ep(100, 100, 10), ep(900, 100, 30), ep(1_100, 200, 0), ep(1_900, 200, 20), ep(2_200, 50, 50)]
    xs, ys = report.training_ir_bins(rows, width=1_000)
    # bin 0: 40/200; bin 1 takes the 200-frame tail at 2,200 (under half a width): 70/450, centred on 1,000-2,200
    assert xs == [500.0, 1_600.0]
    assert ys == pytest.approx([0.2, 70 / 450])
    xs, ys = report.training_ir_bins(rows + [ep(2_600, 50, 0)], width=1_000)  # a tail of 600 frames stays
    assert xs == [500.0, 1_500.0, 2_500.0]
    assert ys == pytest.approx([0.2, 20 / 400, 50 / 100])
    assert report.training_ir_bins([ep(300, 10, 1)], width=1_000) == ([500.0], [0.1])  # one bin stays
    assert report.training_ir_bins([]) == ([], [])
