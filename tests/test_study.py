"""`iarl study` and `iarl report`: the aggregation against hand-computed numbers, the figures, every algorithm
training inside the smoke budget, and a real study that skips finished pairs and resumes an interrupted one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from cluster_util import Proc, free_port, wait_for

from iarl import report
from services import study


def _write_pair(root, name: str, rows: list[dict], frames_per_version: int, done: bool = True) -> None:
    d = root / name
    d.mkdir(parents=True)
    with (d / "eval.jsonl").open("w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
        f.write('{"version": 3, "ir": 0.5')  # a line cut by a kill mid-write is ignored
    with (d / "versions.jsonl").open("w") as f:
        for v in range(1, 1 + max(r["version"] for r in rows)):
            f.write(json.dumps({"version": v, "frames": v * frames_per_version}) + "\n")
    if done:
        (d / "done.json").write_text("{}")


def _row(version: int, ir: float, col: float, r_nt: float = 100.0, r_iat: float = 90.0) -> dict:
    return {
        "version": version, "ir": ir, "collision_rate_nt": col, "collision_rate_iat": col / 2,
        "r_nt": r_nt, "r_iat": r_iat, "success_rate_nt": 1 - col,
    }  # fmt: skip


def test_report_aggregates_the_last_five_evaluations_then_the_seeds(tmp_path) -> None:
    # seed 0: 7 evaluations; the last five have collision 0.1, 0.2, 0.0, 0.0, 0.2 -> mean 0.1; IR mean 0.02
    s0 = [_row(0, 0.9, 0.9), _row(1, 0.8, 0.8)] + [
        _row(v, ir, c)
        for v, ir, c in zip(
            range(2, 7), (0.01, 0.03, 0.02, 0.02, 0.02), (0.1, 0.2, 0.0, 0.0, 0.2), strict=True
        )
    ]
    # seed 1: exactly five; collision mean 0.3, IR mean 0.04; version 2 is logged twice, the last line counts
    s1 = [_row(v, 0.04, c) for v, c in zip(range(5), (0.3, 0.3, 0.9, 0.3, 0.3), strict=True)]
    s1.insert(3, _row(2, 0.04, 0.3))
    _write_pair(tmp_path, "iarl-s0", s0, 1000)
    _write_pair(tmp_path, "iarl-s1", s1, 1500, done=False)
    _write_pair(tmp_path, "ppo-s0", [_row(0, 0.2, 0.5), _row(1, 0.1, 0.3)], 2000)
    (tmp_path / "notes").mkdir()  # a folder of another shape is ignored
    pairs = report.load_study(tmp_path)
    assert sorted((p.algo, p.seed) for p in pairs) == [("iarl", 0), ("iarl", 1), ("ppo", 0)]
    s = report.summarize(pairs)
    iarl = s["iarl"]
    assert iarl["seeds"] == [0, 1] and iarl["finished"] == [True, False]
    assert iarl["nt_collision_last5"]["mean"] == pytest.approx(0.2)  # (0.1 + 0.3) / 2
    assert iarl["nt_collision_last5"]["min"] == pytest.approx(0.1)
    assert iarl["nt_collision_last5"]["max"] == pytest.approx(0.3)
    assert iarl["ir_last5"]["mean"] == pytest.approx(0.03)
    assert iarl["iat_collision_last5"]["mean"] == pytest.approx(0.1)
    assert iarl["frames"] == 6000  # min over seeds of the final version's frames (6 x 1000 vs 4 x 1500)
    assert s["ppo"]["nt_collision_last5"]["mean"] == pytest.approx(0.4)  # fewer than five: all of them
    table = report.table_markdown(s)
    assert "IARL (Imitation)" in table and "20% [10%, 30%]" in table and "22.5%" in table


def test_figures_are_written_and_not_empty(tmp_path) -> None:
    _write_pair(tmp_path, "iarl-s0", [_row(v, 0.1 / (v + 1), 0.1) for v in range(6)], 1000)
    _write_pair(tmp_path, "iarl-s1", [_row(v, 0.2 / (v + 1), 0.2) for v in range(6)], 1000)
    _write_pair(tmp_path, "ppo-s0", [_row(v, 0.3, 0.3) for v in range(6)], 1000)
    out = tmp_path / "out"
    out.mkdir()
    curves = report.figure_curves(report.load_study(tmp_path), out)
    xy = np.stack([np.full(50, 5.0), np.linspace(-1, 11, 50)], 1)
    g = (np.arange(49) % 7 == 0).astype(int)
    flights = {
        "iarl": [report.Flight(90, xy, g, False, True)],
        "ppo": [report.Flight(90, xy + [0.5, 0], g * 0, True, False)],
    }
    traj = report.figure_trajectories(flights, out)
    for path in (curves, traj):
        assert path.is_file() and path.stat().st_size > 10_000
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_figure_3_draws_the_tables_metric_and_separates_ir_below_one_percent(tmp_path) -> None:
    _write_pair(tmp_path, "iarl-s0", [_row(v, 0.02 / (v + 1), 0.1) for v in range(6)], 1000)
    _write_pair(tmp_path, "dagger-s0", [_row(v, 0.004, 0.3) for v in range(6)], 1000)
    fig = report.curves_figure(report.load_study(tmp_path))
    titles = [ax.get_title() for ax in fig.axes]
    assert any("Normal-Test collisions" in t for t in titles) and any(
        "Normal-Test success" in t for t in titles
    )
    ir = next(ax for ax in fig.axes if ax.get_title().startswith("IR"))
    assert ir.get_yscale() == "symlog"  # 0.4% and 0.2% stay apart, as they would not on a 0-10% linear axis
    assert any(list(line.get_ydata()) == [0.01, 0.01] for line in ir.get_lines())  # the 1% line
    collisions = next(ax for ax in fig.axes if ax.get_title() == "Normal-Test collisions")
    dagger = next(
        line for line in collisions.get_lines() if line.get_label() == report.PAPER_LABELS["dagger"]
    )
    assert np.allclose(dagger.get_ydata(), 0.3)


def test_figure_4_flies_each_method_as_its_tests_do_and_the_table_holds_finished_pairs(
    tmp_path, monkeypatch
) -> None:
    """DAgger's tests fly its mean (its sigma is never trained), so its Figure-4 line is the mean's too; a pair
    trained with --sim / --eval-policy is flown in that world and that mode."""
    for name in ("ppo-s0", "iarl-s0", "dagger-s0"):
        _write_pair(tmp_path, name, [_row(v, 0.1, 0.1) for v in range(6)], 1000)
        (tmp_path / name / "done.json").write_text(json.dumps({"algo": name[:-3], "frames": 5000}))
    routed = {"args": {"algo": "iarl", "sim": ["goal_feature=route"], "eval_policy": "mean"}}
    (tmp_path / "iarl-s0" / "config.json").write_text(json.dumps(routed))
    refs = {"ir": {"mean": 0.04, "min": 0.03, "max": 0.05, "n": 5}, "nt_collision": {"mean": 0.4}}
    refs["flown"] = {"policy_mode": "mean", "sim": ["goal_feature=route"]}  # as the IARL pair flies
    expert = {"ir": 0.006, "flown": {"sim": ["goal_feature=route"]}}
    (tmp_path / "references.json").write_text(json.dumps({"untrained_ir": refs, "expert_ir": expert}))
    flown: dict[str, str] = {}
    xy = np.stack([np.full(20, 5.0), np.linspace(-1, 11, 20)], 1)

    def fake_fly(weights, scenes, gate_path, seed=0, policy_mode="sample", sim=None):
        flown[weights["algo"]] = (policy_mode, sim.goal_feature)
        return [report.Flight(s, xy, np.zeros(19, int), False, True) for s in scenes]

    monkeypatch.setattr(report, "load_final_weights", lambda pair: {"algo": pair.algo})
    monkeypatch.setattr(report, "fly_trajectories", fake_fly)
    _write_pair(tmp_path, "sl-s0", [_row(v, 0.3, 0.5) for v in range(2)], 1000, done=False)  # under way
    summary = report.write_report(tmp_path, tmp_path / "out", gate_path="unused", log=lambda m: None)
    assert flown == {"ppo": ("sample", "goal"), "iarl": ("mean", "route"), "dagger": ("mean", "goal")}
    # a pair under way is not in the table (its budget is not the others'), but the report says it is running
    assert set(summary["methods"]) == {"ppo", "iarl", "dagger"} and summary["in_progress"] == ["sl-s0"]
    assert "sl-s0 (2 evaluations, under way" in (tmp_path / "out" / "report.md").read_text()
    assert (tmp_path / "out" / "figure4_trajectories.png").stat().st_size > 10_000


def test_the_references_are_flown_as_the_studys_iarl_pair_and_reflown_when_the_cache_was_not(
    tmp_path, monkeypatch
) -> None:
    """A study trained with --sim / --eval-policy compares IARL with an untrained policy flown the same way; a
    cached reference flown otherwise (one from before the cache said how: sampled, default world) is flown again,
    and one flown the right way is kept."""
    _write_pair(tmp_path, "iarl-s0", [_row(v, 0.1, 0.1) for v in range(6)], 1000)
    (tmp_path / "iarl-s0" / "done.json").write_text(json.dumps({"algo": "iarl", "frames": 5000}))
    routed = {"args": {"algo": "iarl", "sim": ["goal_feature=route"], "eval_policy": "mean"}}
    (tmp_path / "iarl-s0" / "config.json").write_text(json.dumps(routed))
    legacy = {"ir": {"mean": 0.04, "min": 0.03, "max": 0.05, "n": 5}, "nt_collision": {"mean": 0.4}}
    (tmp_path / "references.json").write_text(
        json.dumps({"untrained_ir": legacy, "expert_ir": {"ir": 0.006}})
    )
    calls: list[tuple] = []

    def fake_untrained(seed, gate_path, seeds=(0, 1, 2, 3, 4), policy_mode="sample", sim=None):
        calls.append(("untrained", policy_mode, sim))
        stats = {"mean": 0.02, "min": 0.01, "max": 0.03, "n": 5}
        return {"ir": stats, "nt_collision": stats, "flown": {"policy_mode": policy_mode, "sim": sim}}

    def fake_expert(gate_path, seed=0, sim=None):
        calls.append(("expert", sim))
        return {"ir": 0.005, "scenes": 10, "flown": {"sim": sim}}

    monkeypatch.setattr(report, "untrained_ir", fake_untrained)
    monkeypatch.setattr(report, "expert_ir", fake_expert)
    summary = report.write_report(
        tmp_path, tmp_path / "out", gate_path="unused", trajectories=False, log=print
    )
    route = ["goal_feature=route"]
    assert calls == [("untrained", "mean", route), ("expert", route)]
    assert summary["untrained_ir"]["ir"]["mean"] == 0.02 and summary["expert_ir"]["ir"] == 0.005
    text = (tmp_path / "out" / "report.md").read_text()
    assert "flying its mean, --sim goal_feature=route): IR 2.0% [1.0%, 3.0%]" in text
    calls.clear()
    report.write_report(tmp_path, tmp_path / "out", gate_path="unused", trajectories=False, log=print)
    assert calls == []  # now cached as the pair flies


def test_the_untrained_reference_flies_in_the_mode_and_world_it_is_given(monkeypatch) -> None:
    """untrained_ir hands its mode and world to the evaluation and records them beside the figures."""
    import iarl.evaluation as evaluation

    seen: dict = {}

    class Rep:
        ir, collision_rate_nt = 0.01, 0.0

    def fake_seeds(runner, version, seeds, gate_path, deterministic=False, sim=None, **kw):
        seen.update(version=version, deterministic=deterministic, goal_feature=sim.goal_feature)
        return [Rep() for _ in seeds]

    monkeypatch.setattr(evaluation, "evaluate_seeds", fake_seeds)
    out = report.untrained_ir(0, "unused", seeds=(0, 1), policy_mode="mean", sim=["goal_feature=route"])
    assert seen == {"version": 0, "deterministic": True, "goal_feature": "route"}
    assert out["flown"] == {"policy_mode": "mean", "sim": ["goal_feature=route"]} and out["ir"]["n"] == 2


def test_the_expert_reference_reports_each_test_scene_and_its_rate_is_their_mean(default_gate) -> None:
    """expert_ir flies pi_ref through G on every test scene: one row per scene (the study's notes read the
    route's length and G's take-overs there), and `ir` is the mean of the rows' take-over rates."""
    from iarl.sim import scenarios as scen

    out = report.expert_ir(str(default_gate), seed=0, sim=["goal_feature=route"])
    rows = out["per_scene"]
    assert [r["scene"] for r in rows] == [s.index for s in scen.split(scen.generate())[1]]
    assert out["scenes"] == len(rows) == 10
    assert all(0 < r["steps"] <= 600 and all(0 <= t < r["steps"] for t in r["g_steps"]) for r in rows)
    assert out["ir"] == pytest.approx(np.mean([len(r["g_steps"]) / r["steps"] for r in rows]))
    assert any(r["success"] for r in rows)  # pi_ref arrives: the rows read a real flight's end


@pytest.mark.parametrize("algo", ["iarl", "iarl-noim", "iarl-replay", "ppo", "sl", "dagger"])
def test_every_algorithm_trains_within_the_smoke_budget(algo: str) -> None:
    """The smoke preset's schedule makes each algorithm train (DAgger's period scales with the run)."""
    from iarl.algos import Batch, make_algorithm
    from iarl.algos.batch import synthetic_chunks
    from iarl.config import SEQ_LEN, ModelConfig
    from services.learner.main import algo_config, build_parser

    args = build_parser().parse_args(["--algo", algo, "--preset", "smoke"])
    cfg, total, _run = algo_config(args)
    assert cfg.dagger_aggregate_frames <= total
    learner = make_algorithm(algo, ModelConfig(), cfg, seed=0)
    versions, frames = 0, 0
    while frames < total:
        chunks = synthetic_chunks(
            cfg.iteration_frames // SEQ_LEN, cfg, seed=frames, g_frac=1.0 if algo == "sl" else 0.1
        )
        stats = learner.update(Batch.from_chunks(chunks, cfg))
        frames += cfg.iteration_frames
        versions += int(stats.get("trained", 1.0))
    assert versions >= 1, f"{algo} trained nothing in the smoke budget of {total} frames"


def test_last_version_reads_the_newest_version_and_skips_bad_lines(tmp_path) -> None:
    path = tmp_path / "versions.jsonl"
    assert report.last_version(path) == 0 and report.last_version(path, default=-1) == -1  # no file yet
    lines = [{"version": 3, "frames": 30}, {"version": 7, "frames": 70}, {"version": "8"}, {"frames": 90}]
    path.write_text("".join(json.dumps(r) + "\n" for r in lines) + '{"version": 9, "fra')  # cut mid-write
    assert report.last_version(path) == 7


def test_pairs_run_seed_major() -> None:
    assert study.pair_order(["sl", "iarl"], [0, 1]) == [("sl", 0), ("iarl", 0), ("sl", 1), ("iarl", 1)]


def test_study_rejects_an_unknown_algorithm(tmp_path, capsys) -> None:
    args = study.build_parser().parse_args(["x", "--algos", "iarl,a3c", "--results-dir", str(tmp_path)])
    assert study.main(args) == 2
    assert "a3c" in capsys.readouterr().err


@pytest.mark.slow
def test_study_resumes_an_interrupted_pair_and_skips_a_finished_one(tmp_path) -> None:
    argv = ["study", "t", "--algos", "ppo", "--seeds", "0", "--preset", "smoke", "--total-frames", "1000"]
    argv += ["--iteration-frames", "500", "--actors", "1", "--eval-scenes", "1", "--final-episodes", "2"]
    argv += ["--eval-every", "1"]  # every version is owed a test, so the Ctrl-C below leaves one owed
    argv += ["--quiet"]
    argv += ["--results-dir", str(tmp_path), "--port", str(free_port())]
    pair = tmp_path / "t" / "ppo-s0"
    first = Proc("study1", argv, tmp_path)
    try:
        wait_for(lambda: study.pair_frames(pair) >= 500, 240, "the pair's first version", [first])
        os.kill(first.pid, signal.SIGINT)  # as Ctrl-C: the study stops its cluster
        assert first.proc.wait(timeout=60) == 130
    finally:
        first.stop()
    assert not (pair / "done.json").exists()
    assert (pair / "checkpoints" / "latest.pt").is_file()
    recorded = json.loads((pair / "config.json").read_text())
    assert "status_prefix" not in recorded["args"]  # the study's callable is not a flag of the run
    assert recorded["config"]["algo"]["algo"] == "ppo"
    frames_at_stop = study.pair_frames(pair)
    assert 500 <= frames_at_stop < 1000
    # the Ctrl-C stopped training at once and let the evaluator finish the test of the last trained version
    last = max(_versions(pair / "versions.jsonl"))
    assert last in _versions(pair / "eval.jsonl"), first.text()[-2000:]

    second = subprocess.run(
        [sys.executable, "-m", "iarl.cli", *argv], capture_output=True, text=True, timeout=300
    )
    assert second.returncode == 0, second.stderr[-3000:]
    assert f"resuming at {frames_at_stop} frames" in second.stderr
    assert (
        "resumed from" in (pair / "logs" / "learner.log").read_text()
    )  # the learner continued its checkpoint
    done = json.loads((pair / "done.json").read_text())
    assert done["frames"] >= 1000
    versions = [json.loads(line)["version"] for line in (pair / "versions.jsonl").read_text().splitlines()]
    assert versions == sorted(set(versions))  # the version count continued, never restarted
    with np.load(pair / "final_weights.npz") as z:
        assert z.files and all(np.isfinite(z[k]).all() for k in z.files)
    final = json.loads((pair / "final_eval.json").read_text())  # both tests, once per evaluation seed
    assert final["eval_seeds"] == [0, 1] and len(final["reports"]) == 2
    assert final["summary"]["episodes_per_test"] == 2 and final["policy_mode"] == "sample"
    assert final["version"] == versions[-1]

    t0 = time.monotonic()
    third = subprocess.run(
        [sys.executable, "-m", "iarl.cli", *argv], capture_output=True, text=True, timeout=120
    )
    assert third.returncode == 0 and "1/1 pairs done" in third.stdout
    assert "pair 1/1" not in third.stderr  # nothing was started
    assert time.monotonic() - t0 < 60

    # a larger budget extends the finished pair from its checkpoint; the earlier budget's record stays
    longer = [*argv[: argv.index("--total-frames") + 1], "1500", *argv[argv.index("--total-frames") + 2 :]]
    fourth = subprocess.run(
        [sys.executable, "-m", "iarl.cli", *longer], capture_output=True, text=True, timeout=300
    )
    assert fourth.returncode == 0, fourth.stderr[-3000:]
    assert f"finished at {done['frames']} frames; extending it to 1500" in fourth.stderr
    assert json.loads((pair / f"done.at{done['frames']}.json").read_text()) == done
    assert json.loads((pair / f"final_eval.at{done['frames']}.json").read_text()) == final
    assert (pair / f"final_weights.at{done['frames']}.npz").is_file()
    assert json.loads((pair / "done.json").read_text())["frames"] >= 1500
    more = _versions(pair / "versions.jsonl")
    assert (
        more == sorted(set(more)) and more[len(versions)] == versions[-1] + 1
    )  # went on, not from version 0
    assert json.loads((pair / "final_eval.json").read_text())["version"] == more[-1]
    tested = _versions(pair / "eval.jsonl")
    assert tested == sorted(set(tested))  # no version tested twice over four sittings (resumes skip them)


def _versions(path) -> list[int]:
    return [json.loads(line)["version"] for line in path.read_text().splitlines()]


def test_a_pair_that_cannot_be_extended_is_refused_in_one_line_before_anything_trains(tmp_path) -> None:
    pair = tmp_path / "t" / "ppo-s0"
    pair.mkdir(parents=True)
    (pair / "done.json").write_text(json.dumps({"algo": "ppo", "seed": 0, "frames": 200_000}))
    (pair / "eval.jsonl").write_text('{"version": 0}\n')
    assert study.pair_done(pair, 200_000) and not study.pair_done(pair, 300_000)
    flags = {
        "algo": "ppo",
        "seed": 0,
        "preset": "quick",
        "seq_mode": "chunk",
        "actors": 2,
        "iteration_frames": None,
    }
    assert study.extension_refusal(pair, 200_000, flags) is None  # nothing to extend
    assert "no checkpoint to go on to 300000 from" in study.extension_refusal(pair, 300_000, flags)
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", "study", "t", "--algos", "ppo", "--seeds", "0", "--preset", "quick"]
        + ["--total-frames", "300000", "--results-dir", str(tmp_path), "--port", str(free_port())],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stderr
    assert "ppo-s0 finished at 200000 frames and has no checkpoint" in r.stderr
    assert (pair / "done.json").is_file() and (pair / "eval.jsonl").is_file()  # nothing renamed or lost

    (pair / "checkpoints").mkdir()
    (pair / "checkpoints" / "latest.pt").write_bytes(b"x")
    recorded = {"args": {**flags, "preset": "smoke"}}
    (pair / "config.json").write_text(json.dumps(recorded))
    assert "trained with preset 'smoke' (now 'quick')" in study.extension_refusal(pair, 300_000, flags)
    (pair / "config.json").write_text(json.dumps({"args": flags}))
    assert study.extension_refusal(pair, 300_000, flags) is None
    dagger = {**flags, "algo": "dagger"}
    assert "aggregation period is set by the budget" in study.extension_refusal(pair, 300_000, dagger)
    # a pair recorded before --sim and --eval-policy existed was trained with their defaults
    assert study.extension_refusal(pair, 300_000, {**flags, "sim": [], "eval_policy": "auto"}) is None
    routed = {**flags, "sim": ["goal_feature=route"], "eval_policy": "auto"}
    assert "trained with sim [] (now ['goal_feature=route'])" in study.extension_refusal(
        pair, 300_000, routed
    )

    (pair / "done.json").write_text("{not json")  # unreadable: finished at any budget, never retrained
    assert study.pair_done(pair, 10**9)


def _report(version: int, per_scene: dict[int, list[tuple[bool, float]]]) -> dict:
    """An EvalReport dict: per scene, (Normal-Test collision, IAT episode IR)."""
    nt = [
        {
            "scene": s,
            "reward": 10.0,
            "reward_mix": 9.0,
            "steps": 100,
            "ir": 0.0,
            "collision": c,
            "success": not c,
        }
        for s, rows in per_scene.items()
        for c, _ in rows
    ]
    iat = [
        {
            "scene": s,
            "reward": 10.0,
            "reward_mix": 9.0,
            "steps": 100,
            "ir": ir,
            "collision": False,
            "success": True,
        }
        for s, rows in per_scene.items()
        for _, ir in rows
    ]
    return {"version": version, "r_nt": 10.0, "r_iat": 9.0, "ir": 0.0, "collision_rate_nt": 0.0,
            "success_rate_nt": 1.0, "collision_rate_iat": 0.0, "n_scenes": len(per_scene),
            "per_scene_nt": nt, "per_scene_iat": iat}  # fmt: skip


def test_wilson_interval_against_published_values() -> None:
    from iarl.evaluation import wilson_interval

    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 50)  # no collision in 50 episodes still leaves up to 7.1%
    assert lo == 0.0 and hi == pytest.approx(1.959964**2 / (50 + 1.959964**2), abs=1e-6)


def test_final_tests_pool_per_scene_and_reach_the_table(tmp_path) -> None:
    from iarl.evaluation import EvalReport, pooled_summary

    # two evaluations (seeds) of scenes 90 and 91: scene 90 collides once of 2, scene 91 never;
    # IRs per scene: 90 -> 0.02, 0.04 (mean 0.03, var 0.0002); 91 -> 0.01, 0.01 (mean 0.01, var 0)
    a = _report(7, {90: [(True, 0.02)], 91: [(False, 0.01)]})
    b = _report(7, {90: [(False, 0.04)], 91: [(False, 0.01)]})
    pooled = pooled_summary([EvalReport(**a), EvalReport(**b)])
    assert pooled["episodes_per_test"] == 4 and pooled["scenes"] == 2
    assert pooled["nt_collision"]["rate"] == pytest.approx(0.25)  # (1/2 + 0/2) / 2
    assert pooled["ir"]["mean"] == pytest.approx(0.02)  # (0.03 + 0.01) / 2
    assert pooled["ir"]["se"] == pytest.approx(np.sqrt(0.0002 / 2) / 2)  # sqrt(sum var_s / k_s) / S
    assert pooled["ir"]["lo"] == pytest.approx(0.02 - 1.959964 * np.sqrt(0.0001) / 2)

    _write_pair(tmp_path, "iarl-s0", [_row(v, 0.1, 0.1) for v in range(6)], 1000)
    (tmp_path / "iarl-s0" / "final_eval.json").write_text(
        json.dumps({"eval_seeds": [0, 1], "summary": pooled, "reports": [a, b]})
    )
    _write_pair(tmp_path, "ppo-s0", [_row(v, 0.3, 0.3) for v in range(6)], 1000)  # no final test yet
    s = report.summarize(report.load_study(tmp_path))
    assert s["iarl"]["final_test"]["pooled"] == pooled and "final_test" not in s["ppo"]
    table = report.table_markdown(s)
    assert "25% [5, 70] (4 ep.)" in table  # Wilson 1 of 4: [4.6%, 69.9%]
    assert "2.0% [1.0, 3.0] (4 ep.)" in table  # 0.02 -+ 1.96 x 0.005


def test_a_mean_flying_policys_copied_normal_tests_do_not_narrow_the_interval(tmp_path) -> None:
    from iarl.evaluation import EvalReport, pooled_summary, wilson_interval

    # flown by its mean, a scene's Normal Test is the same episode under every seed: 2 scenes, not 6 episodes
    same = [_report(4, {90: [(True, 0.02 * k)], 91: [(False, 0.01)]}) for k in (1, 2, 3)]
    pooled = pooled_summary([EvalReport(**r) for r in same], nt_deterministic=True)
    assert pooled["episodes_per_test"] == 2 and pooled["episodes_iat"] == 6
    assert pooled["nt_collision"]["rate"] == pytest.approx(0.5)
    assert pooled["nt_collision"]["hi"] == pytest.approx(wilson_interval(1, 2)[1])
    # one episode per scene leaves no variance to estimate: no IR interval rather than one of zero width
    single = pooled_summary([EvalReport(**same[0])])
    assert single["ir"]["se"] is None and single["ir"]["lo"] is None

    _write_pair(tmp_path, "dagger-s0", [_row(v, 0.1, 0.1) for v in range(6)], 1000)
    final = {"eval_seeds": [0, 1, 2], "policy_mode": "mean", "summary": pooled, "reports": same}
    (tmp_path / "dagger-s0" / "final_eval.json").write_text(json.dumps(final))
    s = report.summarize(report.load_study(tmp_path))
    assert s["dagger"]["final_test"]["pooled"]["episodes_per_test"] == 2
    assert "50% [" in report.table_markdown(s) and "(2 ep.)" in report.table_markdown(s)


def test_study_refuses_a_final_test_without_an_error_bar(tmp_path, capsys) -> None:
    args = study.build_parser().parse_args(["t", "--results-dir", str(tmp_path), "--final-episodes", "1"])
    assert study.main(args) == 2
    assert "--final-episodes 1" in capsys.readouterr().err


def test_report_cli_says_what_is_missing(tmp_path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", "report", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "no study folder" in r.stderr and "Traceback" not in r.stderr


def test_a_pair_with_results_but_no_checkpoint_starts_again_with_its_old_lines_set_aside(tmp_path) -> None:
    pair = tmp_path / "iarl-s0"
    pair.mkdir()
    (pair / "eval.jsonl").write_text('{"version": 0}\n')
    (pair / "versions.jsonl").write_text('{"version": 1, "frames": 2000}\n')
    moved = study.set_aside_orphans(pair)
    assert sorted(p.name for p in moved) == ["eval.orphaned.jsonl", "versions.orphaned.jsonl"]
    assert study.pair_frames(pair) == 0  # the pair counts as not started
    assert (pair / "eval.orphaned.jsonl").read_text() == '{"version": 0}\n'

    resumable = tmp_path / "ppo-s0"
    (resumable / "checkpoints").mkdir(parents=True)
    (resumable / "checkpoints" / "latest.pt").write_bytes(b"x")
    (resumable / "eval.jsonl").write_text('{"version": 0}\n')
    assert study.set_aside_orphans(resumable) == []  # a checkpoint to resume from: nothing moves
    assert (resumable / "eval.jsonl").is_file()


def test_an_interrupted_final_test_keeps_the_seeds_it_flew_and_flies_only_the_rest(
    tmp_path, default_gate
) -> None:
    import threading

    from iarl.algos import make_algorithm
    from iarl.config import AlgoConfig, ModelConfig

    pair = tmp_path / "ppo-s0"
    pair.mkdir()
    weights = make_algorithm("ppo", ModelConfig(), AlgoConfig(algo="ppo"), seed=0).export_weights()
    np.savez_compressed(pair / "final_weights.npz", **{k: v.astype(np.float16) for k, v in weights.items()})
    (pair / "versions.jsonl").write_text('{"version": 3, "frames": 3000}\n')
    partial = pair / (study.FINAL_TEST + ".partial")

    stop = threading.Event()
    watcher = threading.Thread(
        target=lambda: wait_for(partial.is_file, 300, "the first seed's line", every=0.01) and stop.set(),
        daemon=True,
    )
    watcher.start()
    assert study.final_test(pair, "ppo", 3, stop, n_scenes=1) is False  # stopped during the second seed
    kept = json.loads(partial.read_text())
    assert kept["version"] == 3 and len(kept["reports"]) == 1 and not (pair / study.FINAL_TEST).exists()

    assert study.final_test(pair, "ppo", 3, threading.Event(), n_scenes=1) is True
    final = json.loads((pair / study.FINAL_TEST).read_text())
    assert final["eval_seeds"] == [0, 1, 2] and len(final["reports"]) == 3
    assert final["reports"][0] == kept["reports"][0]  # seed 0 was not flown again
    assert not partial.exists()
    # a final test of another version does not reuse the seeds of this one
    (pair / "versions.jsonl").write_text('{"version": 4, "frames": 4000}\n')
    partial.write_text(json.dumps(kept))
    assert study._read_partial(partial, {"version": 4, "policy_mode": "sample", "n_scenes": 1}) == []
