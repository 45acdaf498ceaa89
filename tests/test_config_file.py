"""`iarl up --config FILE` and `iarl study NAME --config FILE` (iarl/config_file.py): a run's config.json runs
it again with the same resolved configuration, TOML and YAML files carry every flag, the typed flags win, and a
bad file is one line and exit 2."""

from __future__ import annotations

import json

import pytest

from iarl import cli
from services.up import run_record


def _parse(argv: list[str]):
    parser = cli.build_parser()
    return parser.parse_args(cli._expand_config(parser, argv))


def test_a_runs_config_json_reproduces_its_resolved_config_with_its_sim_overrides(tmp_path) -> None:
    typed = ["up", "--preset", "smoke", "--algo", "ppo", "--actors", "3", "--envs", "2", "--seed", "4"]
    typed += ["--iteration-frames", "700", "--epochs", "3", "--total-frames", "4200", "--run", "r1"]
    typed += ["--sim", "collision_penalty=50", "--sim", "goal_feature=route", "--eval-policy", "mean"]
    _, record = run_record(_parse(typed))
    # the resolved part holds what the flags resolve to, not only the flags
    assert record["config"]["sim"]["collision_penalty"] == 50.0
    assert record["config"]["sim"]["goal_feature"] == "route"
    assert record["config"]["algo"]["iteration_frames"] == 700 and record["config"]["algo"]["epochs"] == 3
    assert record["config"]["total_frames"] == 4200 and record["config"]["drones_per_actor"] == 2
    path = tmp_path / "config.json"
    path.write_text(json.dumps(record, indent=2, default=str))

    _, again = run_record(_parse(["up", "--config", str(path)]))
    assert again["config"] == record["config"]
    assert {k: v for k, v in again["args"].items() if k != "config"} == {
        k: v for k, v in record["args"].items() if k != "config"
    }


def test_toml_and_yaml_files_carry_flags_and_the_typed_ones_win(tmp_path) -> None:
    (tmp_path / "run.toml").write_text(
        'preset = "smoke"\nactors = 1\ntotal-frames = 1500\nsim = ["collision_penalty=40"]\ninsecure = true\n'
    )
    args = _parse(
        ["up", "--config", str(tmp_path / "run.toml"), "--actors", "3", "--sim", "collision_penalty=60"]
    )
    assert (args.preset, args.actors, args.total_frames, args.insecure) == ("smoke", 3, 1500, True)
    cfg, _ = run_record(args)
    assert cfg.sim.collision_penalty == 60.0  # the typed override of the field wins
    (tmp_path / "study.yaml").write_text("algos: [iarl, dagger]\nseeds: [0, 1]\ntotal_frames: 200000\n")
    args = _parse(["study", "s", "--config", str(tmp_path / "study.yaml"), "--seeds", "2"])
    assert (args.name, args.algos, args.seeds, args.total_frames) == ("s", "iarl,dagger", "2", 200000)


@pytest.mark.parametrize(
    ("name", "text", "said"),
    [
        ("bad.yaml", "bogus: 3\n", "unknown key 'bogus'"),
        ("bad.toml", "actors = \n", "not valid TOML"),
        ("bad.json", "{", "not valid JSON"),
        ("bad.yaml", "actors: -3\n", "--actors"),
        ("bad.yaml", "- a list\n", "want a table of flags"),
        ("bad.ini", "actors=1\n", "must be one of"),
        ("missing.toml", None, "No such file"),
    ],
)
def test_a_bad_config_file_is_one_line_and_exit_2(tmp_path, capsys, name, text, said) -> None:
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    with pytest.raises(SystemExit) as exit_info:
        code = cli.main(["up", "--config", str(path)])
        raise SystemExit(code)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
