"""`iarl up`: how it lays out the cluster on the cores it has."""

from __future__ import annotations

from services.up import build_parser, learner_threads, service_commands


def test_learner_threads_leave_a_core_per_actor_and_the_evaluator() -> None:
    assert learner_threads(actors=2, cores=2) == 1  # 2 cores: oversubscribed threads only wait
    assert learner_threads(actors=1, cores=2) == 1
    assert learner_threads(actors=2, cores=8) == 5
    assert learner_threads(actors=2, cores=64) == 8  # more threads stop paying for this model


def test_the_learner_gets_its_thread_count(tmp_path) -> None:
    args = build_parser().parse_args(["--preset", "smoke", "--actors", "2"])
    cmds = {name: argv for name, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447")}
    argv = cmds["learner"]
    assert argv[argv.index("--threads") + 1] == str(learner_threads(2))
    assert {"actor0", "actor1", "expert0", "expert1", "evaluator"} <= set(cmds)
