"""`iarl up`: how it lays out the cluster on the cores it has, one short run end to end, and `--console`: one
actor handed to a person through the pilot console (its page and telemetry over a live secure cluster)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from cluster_util import Proc, free_port, wait_for

from iarl.process import learner_threads
from services.common import ServiceError
from services.secrets import ensure_cluster_secrets
from services.up import Status, build_parser, console_url, service_commands


def test_learner_threads_take_every_core_because_actors_idle_during_updates() -> None:
    # flow control (iarl.flow): no actor flies while the learner updates, so the update gets the machine
    assert learner_threads(actors=2, cores=2) == 2
    assert learner_threads(actors=1, cores=1) == 1
    assert learner_threads(actors=2, cores=8) == 8
    assert learner_threads(actors=2, cores=64) == 8  # more threads stop paying for this model


def test_every_service_of_a_run_shares_its_sim_flags_and_each_parses_them(tmp_path) -> None:
    from services.actor.main import build_parser as actor_parser
    from services.evaluator.main import build_parser as evaluator_parser
    from services.learner.main import build_parser as learner_parser

    argv = ["--preset", "quick", "--sim", "goal_feature=route", "--sim", "intervention_penalty=25"]
    args = build_parser().parse_args([*argv, "--eval-policy", "mean"])
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    parsers = {
        "learner": learner_parser,
        "actor0": actor_parser,
        "actor1": actor_parser,
        "evaluator": evaluator_parser,
    }
    for name, parser in parsers.items():
        parsed = parser().parse_args(cmds[name][1:])  # the command without its service name
        assert parsed.sim == ["goal_feature=route", "intervention_penalty=25"], name
    assert evaluator_parser().parse_args(cmds["evaluator"][1:]).eval_policy == "mean"
    assert "--sim" not in cmds["expert0"]  # the expert plans in the world it is given; it builds no env
    plain = build_parser().parse_args(["--preset", "quick"])
    assert all("--sim" not in a for _, a, _ in service_commands(plain, "r", tmp_path, "tcp/127.0.0.1:7447"))


def test_evaluator_tests_every_10000_frames_as_the_paper_and_runs_below_training(tmp_path) -> None:
    args = build_parser().parse_args(["--preset", "quick"])  # 2,000-frame iterations
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    ev = cmds["evaluator"]
    assert ev[ev.index("--every") + 1] == "5"
    args = build_parser().parse_args(["--preset", "quick", "--eval-every", "2"])
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    assert cmds["evaluator"][cmds["evaluator"].index("--every") + 1] == "2"
    # DAgger makes one version per aggregation period (200,000 / 10 refits = 20,000 frames): test every one
    args = build_parser().parse_args(["--preset", "quick", "--algo", "dagger", "--total-frames", "200000"])
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    assert cmds["evaluator"][cmds["evaluator"].index("--every") + 1] == "1"


def test_status_line_of_a_resumed_run_counts_this_sittings_frames_only(monkeypatch) -> None:
    clock = {"t": 1000.0}
    monkeypatch.setattr("services.up.time.monotonic", lambda: clock["t"])
    status = Status(200_000, quiet=True)
    clock["t"] = (
        1030.0  # startup: the learner speaks 30 s after `iarl up`, from its checkpoint's 56,000 frames
    )
    status.learner = {"frames": 56_000, "pending": 0, "version": 28, "state": "collecting"}
    assert "(0/s)" in status.line() and "ETA ?" in status.line()
    clock["t"] = 1130.0
    status.learner = {"frames": 60_000, "pending": 1_000, "version": 30, "state": "collecting"}
    line = status.line()
    assert "frames 61000/200000 (50/s)" in line  # 5,000 frames in 100 s, not 61,000 in 130 s
    assert "ETA 2780s" in line


def test_a_resumed_run_shows_its_last_test_until_the_next_and_skips_bad_lines(tmp_path) -> None:
    from services.up import read_eval_rows

    good = {"version": 40, "ir": 0.051, "collision_rate_nt": 0.2, "r_nt": 3100.0, "r_iat": 3200.0}
    (tmp_path / "eval.jsonl").write_text(
        json.dumps({**good, "version": 35, "ir": 0.06})
        + "\n"
        + json.dumps(good)
        + "\n{not json\n"
        + json.dumps({"version": 41, "ir": "high"})  # a field of the wrong type: skipped, not shown
        + "\n"
    )
    rows = read_eval_rows(tmp_path / "eval.jsonl")
    assert [r["version"] for r in rows] == [35, 40]
    assert read_eval_rows(tmp_path / "missing.jsonl") == []
    status = Status(200_000, quiet=True)
    assert "no eval yet" in status.line()
    assert status.tested() == -1
    status.resume_from(tmp_path / "eval.jsonl")
    assert "eval v40 IR 0.051 collisions 20%" in status.line()
    assert status.tested() == 40  # a resumed run owes no test of a version its last sitting tested


def test_the_learner_gets_its_thread_count(tmp_path) -> None:
    args = build_parser().parse_args(["--preset", "smoke", "--actors", "2"])
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    argv = cmds["learner"]
    assert argv[argv.index("--threads") + 1] == str(learner_threads(2))
    assert {"actor0", "actor1", "expert0", "expert1", "evaluator"} <= set(cmds)


def _processes_mentioning(marker: str) -> list[int]:
    """PIDs whose command line contains `marker` (every child of a run carries its run name)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if marker in cmdline:
                pids.append(int(entry.name))
    return pids


@pytest.mark.slow
def test_iarl_up_trains_evaluates_checkpoints_and_leaves_no_process(tmp_path) -> None:
    port = free_port()
    run = f"up-test-{port}"
    argv = ["up", "--preset", "smoke", "--actors", "2", "--total-frames", "1000", "--iteration-frames", "500"]
    argv += ["--eval-scenes", "2", "--port", str(port), "--runs-dir", str(tmp_path), "--run", run, "--quiet"]
    up = Proc("up", argv, tmp_path)
    try:
        rc = up.proc.wait(timeout=420)
    finally:
        up.stop()
    out = up.text()
    assert rc == 0, out[-3000:]
    run_dir = tmp_path / run
    evals = [json.loads(line) for line in (run_dir / "eval.jsonl").read_text().splitlines()]
    assert len({e["version"] for e in evals}) >= 2, evals
    assert max(e["version"] for e in evals) >= 2  # two updates of 500 frames each were trained
    assert all(e["n_scenes"] == 2 for e in evals)
    assert list((run_dir / "checkpoints").glob("*.pt")), "no checkpoint written"
    assert json.loads((run_dir / "config.json").read_text())["args"]["run"] == run
    assert "trained to version" in out
    # the actors' logins may report their episodes' ends (the router's access rules), and the learner kept them
    episodes = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    # (an actor still in its first episode when the budget is reached has none to report)
    assert episodes and {e["actor"] for e in episodes} <= {"actor0", "actor1"}, episodes[:4]
    _assert_tensorboard_curves(run_dir, evals)
    # every child (router, learner, actors, experts, evaluator) is gone once `iarl up` returns
    deadline = time.monotonic() + 10
    while _processes_mentioning(run) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _processes_mentioning(run) == []

    # the run's checkpoint evaluates offline, and `iarl eval` stops at once on SIGTERM
    ckpt = run_dir / "checkpoints" / "latest.pt"
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", "eval", str(ckpt), "--scenes", "1", "--json"],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    assert report["version"] == max(e["version"] for e in evals) and report["n_scenes"] == 1
    assert 0.0 <= report["ir"] <= 1.0
    long_eval = Proc("eval", ["eval", str(ckpt)], tmp_path)  # all 10 scenes: minutes if not stopped
    try:
        time.sleep(8)  # past start-up, into the flights
        assert long_eval.alive()
        long_eval.proc.send_signal(signal.SIGTERM)
        assert long_eval.proc.wait(timeout=20) == 130
    finally:
        long_eval.stop()


def _assert_tensorboard_curves(run_dir: Path, evals: list[dict]) -> None:
    """`tensorboard --logdir` on the run's folder: the learner's training curves at each version's frames, and
    the evaluator's tests at the frames of the versions it tested (read back with tensorboard's own reader)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    board = EventAccumulator(str(run_dir))
    board.Reload()
    tags = set(board.Tags()["scalars"])
    train = {"train/policy_loss", "train/kl", "train/beta", "train/sigma", "train/explained_variance"}
    train |= {"train/intervened_frac", "train/frames_per_s", "train/value_loss"}
    tests = {"eval/r_nt", "eval/r_iat", "eval/ir", "eval/collision_rate_nt", "eval/success_rate_nt"}
    assert train | tests <= tags, sorted(tags)
    versions = [json.loads(line) for line in (run_dir / "versions.jsonl").read_text().splitlines()]
    assert [e.step for e in board.Scalars("train/sigma")] == [v["frames"] for v in versions]
    frames_of = {v["version"]: v["frames"] for v in versions} | {0: 0}
    tested = sorted({frames_of[e["version"]] for e in evals})
    assert sorted(e.step for e in board.Scalars("eval/ir")) == tested
    by_step = {e.step: e.value for e in board.Scalars("eval/ir")}
    assert all(by_step[frames_of[e["version"]]] == pytest.approx(e["ir"], abs=1e-6) for e in evals)


def _cmds(argv: list[str], tmp_path: Path, secrets=None) -> dict[str, list[str]]:
    args = build_parser().parse_args(argv)
    return {name: a for name, a, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447", secrets)}


def _flag(argv: list[str], flag: str) -> str:
    return argv[argv.index(flag) + 1]


def test_console_is_its_actors_expert_on_loopback_and_logs_in_as_itself_with_that_actors_keys_only(
    tmp_path,
) -> None:
    s = ensure_cluster_secrets(tmp_path / "secrets", "r", ["actor0", "actor1"], console="actor0")
    cmds = _cmds(["--preset", "smoke", "--console"], tmp_path, s)  # no ACTOR: the first one
    # the console answers actor0's expert queries (the person, else the algorithm's gated expert): no expert0
    assert "expert0" not in cmds and {"console", "actor0", "expert1", "actor1"} <= set(cmds)
    console = cmds["console"]
    assert console[:3] == ["console", "--actor", "actor0"] and "--watch" not in console
    assert _flag(console, "--expert-mode") == "gated" and _flag(console, "--listen") == "127.0.0.1:8080"
    assert _flag(console, "--user") == "console0" and _flag(console, "--password-file").endswith(
        "console0.pw"
    )
    assert console_url(build_parser().parse_args(["--console-port", "8123"])) == "http://127.0.0.1:8123/"

    # the router's rules: console0 may serve actor0's expert and watch actor0 and the evaluations, nothing else;
    # expert0, whose place it takes, has no rules in this start
    rules = json.loads(s.acl.read_text())
    mine = [r for r in rules["rules"] if r["id"].startswith("console0-")]
    allowed = {(m, r["flows"][0], k) for r in mine for m in r["messages"] for k in r["key_exprs"]}
    assert allowed == {
        ("declare_queryable", "ingress", "iarl/r/expert/actor0"),
        ("reply", "ingress", "iarl/r/expert/actor0"),
        ("query", "egress", "iarl/r/expert/actor0"),
        ("liveliness_token", "ingress", "iarl/r/alive/expert/actor0"),
        ("declare_subscriber", "ingress", "iarl/r/telemetry/actor0"),
        ("declare_subscriber", "ingress", "iarl/r/eval"),
        ("put", "egress", "iarl/r/telemetry/actor0"),
        ("put", "egress", "iarl/r/eval"),
    }
    users = {u for subj in rules["subjects"] for u in subj["usernames"]}
    assert "console0" in users and "expert0" not in users and "expert1" in users
    assert not any(r["id"].startswith("expert0-") for r in rules["rules"])

    # a named actor; an algorithm whose actors ask no expert gets a watch-only console (a viewer login)
    assert "expert0" in _cmds(["--console", "actor1"], tmp_path) and "expert1" not in _cmds(
        ["--console", "actor1"], tmp_path
    )
    s = ensure_cluster_secrets(tmp_path / "ppo", "r", ["actor0"], console="actor0", console_flies=False)
    watch = _cmds(["--algo", "ppo", "--actors", "1", "--console"], tmp_path, s)["console"]
    assert "--watch" in watch and "--expert-mode" not in watch
    viewer = [r for r in json.loads(s.acl.read_text())["rules"] if r["id"].startswith("console0-")]
    assert {m for r in viewer for m in r["messages"]} == {"declare_subscriber", "put"}
    with pytest.raises(ServiceError, match="no such actor"):
        _cmds(["--console", "actor7"], tmp_path)


@pytest.mark.slow
def test_iarl_up_console_serves_the_page_and_the_actors_frames_and_a_person_can_take_over(
    tmp_path, default_gate
) -> None:
    pytest.importorskip("aiohttp", reason="aiohttp is not installed (extra `console`)")
    import asyncio

    import aiohttp

    port, web_port = free_port(), free_port()
    run = f"up-console-{port}"
    argv = ["up", "--preset", "smoke", "--actors", "1", "--console", "--console-port", str(web_port)]
    # frames enough that the run never ends under the test; one test scene per evaluation keeps the load down
    argv += ["--total-frames", "1000000", "--eval-scenes", "1", "--port", str(port)]
    argv += ["--runs-dir", str(tmp_path), "--run", run, "--quiet"]
    up = Proc("up", argv, tmp_path)
    url = f"http://127.0.0.1:{web_port}/"
    try:
        # printed once the page can be opened (even with --quiet)
        wait_for(lambda: url in up.text() or not up.alive(), 180, "the console's URL", [up])
        assert up.alive(), up.text()[-3000:]
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and "iarl pilot console" in r.read().decode()

        async def watch_and_fly() -> dict:
            out: dict = {"frames": []}
            async with aiohttp.ClientSession() as s:
                async with s.ws_connect(url.replace("http", "ws") + "ws") as ws:
                    end = time.monotonic() + 120
                    while time.monotonic() < end and len(out["frames"]) < 8:
                        msg = json.loads((await ws.receive(timeout=60)).data)
                        if msg["type"] == "hello":
                            out["hello"] = msg
                        elif msg["type"] == "frame":
                            out["frames"].append(msg)
                    # a person takes over: held input (fresher than the 0.3 s stale bound), then let go; the page
                    # is told it flies (a control message) while it holds
                    hold = {"type": "input", "hold": True, "pitch": 0.6, "roll": 0.0, "source": "keyboard"}
                    out["roles"] = set()
                    seq, until = 0, time.monotonic() + 1.5
                    while time.monotonic() < until:
                        seq += 1
                        await ws.send_str(json.dumps(hold | {"seq": seq}))
                        with contextlib.suppress(asyncio.TimeoutError):
                            msg = json.loads((await ws.receive(timeout=0.1)).data)
                            if msg["type"] == "control":
                                out["roles"].add(msg["role"])
                    await ws.send_str(json.dumps(hold | {"seq": seq + 1, "hold": False}))
                async with s.get(url + "api/state") as r:
                    out["state"] = await r.json()
            return out

        got = asyncio.run(asyncio.wait_for(watch_and_fly(), 240))
        assert got["hello"]["actor"] == "actor0" and got["hello"]["watch"] is False
        assert got["hello"]["expert_mode"] == "gated"  # the algorithm's expert is the fallback
        frames = got["frames"]
        assert len(frames) == 8 and all(f["actor"] == "actor0" and f["backend"] == "sim" for f in frames)
        assert (
            len({(f["episode"], f["step"]) for f in frames}) == 8
        )  # the drone flies: every frame a new step
        assert len(frames[0]["depth"]) > 1000 and frames[0]["depth_shape"] == [30, 45]
        # steps the console answered itself carry its simulated expert's a_ref
        assert any(f["sim_a_ref"] is not None for f in frames), frames[-1]
        assert "flying" in got["roles"], got["roles"]
        takeover = got["state"]["takeovers"][0]
        assert takeover["first_reply"] is not None and takeover["replies"] >= 1, got["state"]["takeovers"]
        assert up.alive()
    finally:
        rc = up.stop()
    out = up.text()
    assert rc == 130, out[-3000:]  # stopped as by Ctrl-C
    assert out.count(url) == 1 and "pilot console for actor0" in out
    deadline = time.monotonic() + 10
    while _processes_mentioning(run) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _processes_mentioning(run) == []
