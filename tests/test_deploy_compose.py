"""Deployment (deploy/), read statically: the compose file and the image. Every image is pinned, every service
has a restart policy, a healthcheck, log rotation and limits, and every `iarl` command the services run (after
compose's `${VAR:-default}` substitution, as its entrypoint script runs it) parses and names the router; every
compose variable is documented; the override files change what they say; the Dockerfile layers its dependencies
before the code, builds the caches with deploy/build-caches.sh and runs iarl as a non-root user.
"""

from __future__ import annotations

import re
import shlex
from importlib import metadata

import pytest
from deploy_util import (
    BASE_IMAGE,
    COMPOSE,
    CPU_TORCH_INDEX,
    DEPLOY,
    DOCKERFILE,
    DRONE_SLOTS,
    LOCAL_BASE_IMAGE,
    LOGIN_ENTRYPOINT,
    OVERRIDES,
    PAIR_ENTRYPOINT,
    ROOT,
    SLOTS,
    compose_binary,
    compose_config,
    defaults,
    dockerfile_cache_commands,
    flag,
    iarl_commands,
    iarl_services,
    load_compose,
    named_mounts,
    one_shot,
    read_yaml,
    variables,
    yaml,
)


def test_compose_images_are_pinned_and_every_iarl_command_parses():
    from iarl.cli import build_parser

    raw = yaml.safe_load(COMPOSE.read_text())
    refs = variables(raw)
    assert refs, "the compose file should take its sizes from variables"
    # every variable has a default, but a secret (`${VAR:?why}`: compose refuses to start without it)
    assert all(op in (":-", ":?") for _n, op in refs), (
        f"every variable needs a default or is required: {refs}"
    )
    compose = load_compose()
    services = compose["services"]
    assert {"secrets", "router", "learner", "actor", "evaluator", "prometheus", "grafana"} <= set(services)
    assert one_shot(compose) == {"secrets"}
    version = metadata.version("iarl")
    for name, svc in services.items():
        image = svc["image"]
        repo, _, tag = image.rpartition(":")
        assert repo and "/" not in tag and tag and tag != "latest", f"{name}: image {image} is not pinned"
        assert re.search(r"\d", tag), f"{name}: image {image} needs a concrete version tag"
        assert svc.get("restart") in ("on-failure", "unless-stopped", "always"), f"{name}: no restart policy"
        if name in one_shot(compose):  # runs for a second and exits: nothing to check the health of
            assert svc.get("healthcheck") == {"disable": True} and svc["restart"] == "on-failure", name
        else:
            assert svc.get("healthcheck", {}).get("test"), f"{name}: no healthcheck"
        # log rotation and CPU/memory limits on every service
        assert svc.get("logging", {}).get("options", {}).get("max-size"), f"{name}: no log rotation"
        limits = svc.get("deploy", {}).get("resources", {}).get("limits", {})
        assert limits.get("cpus") and limits.get("memory"), f"{name}: no CPU or memory limit"
    # compose's merge tags (!reset) keep their value when read as plain YAML
    zenohd = yaml.safe_load(re.sub(r"!reset\b", "", OVERRIDES["zenohd"].read_text()))["services"]["router"]
    assert zenohd["image"] == f"eclipse/zenoh:{metadata.version('eclipse-zenoh')}", (
        "the official router image must match the eclipse-zenoh binding"
    )
    parser = build_parser()
    iarl = iarl_services(compose)
    assert set(iarl) == {"router", "learner", "actor", "evaluator"}
    seen: dict[str, list[str]] = {}
    for name, svc in iarl.items():
        assert svc["image"] == f"iarl:{version}", f"{name}: the iarl image tag should be the package version"
        assert svc["healthcheck"]["test"] == ["CMD", "iarl-healthcheck"], f"{name}: the image's healthcheck"
        if name == "router":
            assert svc["restart"] == "unless-stopped"
            ((_, argv),) = iarl_commands(name, svc)
            args = parser.parse_args(argv)
            assert args.verb == "router" and args.listen == ["tcp/0.0.0.0:7447"] and args.metrics_port > 0
            assert args.usrpwd_file and args.acl_file and not args.insecure, "the router requires logins"
            continue
        assert svc["build"]["dockerfile"] == "deploy/Dockerfile"
        assert svc["restart"] == "on-failure"
        for role, argv in iarl_commands(name, svc):
            try:
                args = parser.parse_args(argv)
            except SystemExit:
                pytest.fail(f"{name} ({role}): `iarl {shlex.join(argv)}` does not parse")
            assert args.verb == role and (role != "expert" or args.expert_verb == "serve"), (name, role, argv)
            assert args.connect == ["tcp/router:7447"], f"{name} ({role}) must name the router explicitly"
            assert args.metrics_port > 0, f"{name} ({role}) needs a --metrics-port"
            seen[role] = argv
    # the parts of the cluster agree on the run, the algorithm and the LSTM sequence mode
    assert len({flag(a, "--run") for a in seen.values()}) == 1
    assert flag(seen["learner"], "--algo") == flag(seen["actor"], "--algo")
    assert len({flag(seen[r], "--seq-mode") for r in ("learner", "actor", "evaluator")}) == 1
    assert seen["expert"][:2] == ["expert", "serve"]
    # the router listens where the services connect, and the host port maps onto it
    assert "7447:7447" in " ".join(services["router"]["ports"])
    # the official router reads the config the secrets service makes from zenoh/router.json5 (secure default)
    assert zenohd["command"] == ["-c", "/secrets/router/zenohd.json5"]
    # checkpoints and evaluation results live on named volumes
    learner_mounts = named_mounts(iarl["learner"], compose)
    assert any(flag(seen["learner"], "--run-dir").startswith(t + "/") for t in learner_mounts)
    assert any(
        flag(seen["evaluator"], "--out").startswith(t + "/") for t in named_mounts(iarl["evaluator"], compose)
    )
    for name in ("prometheus", "grafana"):
        assert named_mounts(services[name], compose), f"{name} keeps its data on a named volume"
    # a MAVSDK actor's spool (runs/<run>/spool/<actor> under the image's WORKDIR /data) is on a named volume
    assert named_mounts(iarl["actor"], compose).get("/data/runs") == "spool"
    for svc in services.values():  # every bind mount exists in deploy/
        for v in svc.get("volumes", []):
            source = str(v).split(":")[0]
            if source.startswith("./"):
                assert (DEPLOY / source).exists(), f"bind mount {source} is missing"


def test_every_compose_variable_is_documented_in_the_readme():
    """Every variable of the compose file and of the overrides a user runs (GPU, official router) is in
    deploy/README.md and deploy/.env.example, and a variable has one default across the files."""
    readme = (DEPLOY / "README.md").read_text()
    example = (DEPLOY / ".env.example").read_text()
    docs = [read_yaml(COMPOSE), read_yaml(OVERRIDES["gpu"]), read_yaml(OVERRIDES["zenohd"])]
    names = {n for doc in docs for n, _op in variables(doc)}
    missing = sorted(n for n in names if n not in readme)
    assert not missing, f"deploy/README.md does not mention {missing}"
    missing = sorted(n for n in names if not re.search(rf"^{n}=", example, re.M))
    assert not missing, f"deploy/.env.example does not set {missing}"
    base = defaults(docs[0])
    for doc in docs[1:]:
        for n, d in defaults(doc).items():
            assert base.get(n, d) == d, (
                f"{n}: default {d!r} in an override, {base[n]!r} in docker-compose.yml"
            )


def test_defaults_build_on_any_machine_and_ci_keeps_its_local_base():
    """A newcomer's `up --build` pulls a public base image and installs PyTorch's CPU torch; CI builds on the
    image it makes from Debian's packages, through the variable and the build argument, not the defaults."""
    compose = load_compose()
    for name, svc in iarl_services(compose).items():
        if "build" not in svc:
            continue
        args = svc["build"]["args"]
        assert args["BASE_IMAGE"] == BASE_IMAGE, f"{name}: default base image {args['BASE_IMAGE']}"
        assert args["TORCH_INDEX_URL"] == CPU_TORCH_INDEX, f"{name}: torch index {args['TORCH_INDEX_URL']}"
    assert re.search(rf"^ARG BASE_IMAGE={re.escape(BASE_IMAGE)}$", DOCKERFILE.read_text(), re.M)
    overridden = load_compose({"IARL_BASE_IMAGE": LOCAL_BASE_IMAGE})["services"]["learner"]["build"]["args"]
    assert overridden["BASE_IMAGE"] == LOCAL_BASE_IMAGE
    ci = (ROOT / "scripts" / "ci_compose.sh").read_text()
    assert f"export IARL_BASE_IMAGE={LOCAL_BASE_IMAGE}" in ci
    assert '--build-arg "BASE_IMAGE=$IARL_BASE_IMAGE"' in ci, "CI's docker build must name its local base"
    assert LOCAL_BASE_IMAGE in (ROOT / "scripts" / "build_base_images.sh").read_text()
    # deploy/.env.example, copied to deploy/.env, keeps these defaults (an empty index there would be PyPI's CUDA torch)
    example = dict(
        ln.split("=", 1)
        for ln in (DEPLOY / ".env.example").read_text().splitlines()
        if re.match(r"IARL_\w+=", ln)
    )
    for n, d in defaults(read_yaml(COMPOSE)).items():
        if n in example:
            assert example[n] == d, f".env.example sets {n}={example[n]}, the compose default is {d!r}"


def test_compose_config_of_the_defaults_and_the_gpu_override():
    """`docker compose config` itself (no engine needed), in a clean environment: the defaults above, and the GPU
    override changing the learner alone."""
    binary = compose_binary()
    if binary is None:
        pytest.skip(
            "no Compose v2 CLI (docker compose, docker-compose, or scripts/ci_compose.sh's compose-go)"
        )
    base = compose_config(binary, COMPOSE)
    for name in ("router", "learner", "actor", "evaluator"):
        svc = base["services"][name]
        assert svc["image"] == f"iarl:{metadata.version('iarl')}"
    assert base["services"]["learner"]["build"]["args"]["BASE_IMAGE"] == BASE_IMAGE
    assert base["services"]["actor"]["build"]["args"]["TORCH_INDEX_URL"] == CPU_TORCH_INDEX
    secrets = base["services"]["secrets"]["command"]
    assert secrets[secrets.index("--actors") + 1] == str(SLOTS)
    assert base["services"]["actor"]["environment"]["IARL_DRONE_SLOTS"] == str(DRONE_SLOTS)
    ci = compose_config(binary, COMPOSE, env={"IARL_BASE_IMAGE": LOCAL_BASE_IMAGE})
    assert ci["services"]["learner"]["build"]["args"]["BASE_IMAGE"] == LOCAL_BASE_IMAGE
    gpu = compose_config(binary, COMPOSE, OVERRIDES["gpu"])
    changed = sorted(n for n in base["services"] if base["services"][n] != gpu["services"][n])
    assert changed == ["learner"], f"the GPU override changes {changed}"
    assert {k: v for k, v in base.items() if k != "services"} == {
        k: v for k, v in gpu.items() if k != "services"
    }
    b, g = base["services"]["learner"], gpu["services"]["learner"]
    assert g["image"] != b["image"] and "cuda" in g["image"], "the CUDA learner has an image of its own"
    assert g["build"]["args"]["TORCH_INDEX_URL"] != CPU_TORCH_INDEX
    assert {k: v for k, v in g["build"]["args"].items() if k != "TORCH_INDEX_URL"} == {
        k: v for k, v in b["build"]["args"].items() if k != "TORCH_INDEX_URL"
    }
    assert flag(g["command"], "--device") == "cuda" and flag(b["command"], "--device") == "cpu"
    at = b["command"].index("--device") + 1
    assert g["command"][:at] + g["command"][at + 1 :] == b["command"][:at] + b["command"][at + 1 :]
    (dev,) = g["deploy"]["resources"]["reservations"]["devices"]
    assert dev["driver"] == "nvidia" and dev["capabilities"] == ["gpu"]


def test_dockerfile_layers_builds_the_caches_and_runs_iarl_unprivileged():
    from iarl.cli import build_parser

    text = DOCKERFILE.read_text()
    lines = re.sub(r"\\\n", " ", text).splitlines()
    instr = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
    # the base: a Debian 12 image with Python 3.11, by default the public one (CI: its own, from Debian's packages)
    assert re.search(rf"^ARG BASE_IMAGE={re.escape(BASE_IMAGE)}$", text, re.M)
    # no package host is named: pip's own configuration, or a wheelhouse / extra index passed as build arguments
    assert not re.search(r"https?://(?!127\.0\.0\.1)", "\n".join(instr)), "the Dockerfile names a host"
    assert re.search(r'^ARG TORCH_INDEX_URL=""$', text, re.M) and re.search(
        r'^ARG WHEELS_URL=""$', text, re.M
    )
    # dependencies in their own stage, from pyproject.toml and constraints.txt only, before any code
    pip = [ln for ln in instr if "pip install" in ln]
    deps_at = next(i for i, ln in enumerate(instr) if "-c constraints.txt -r requirements.txt" in ln)
    assert '"dependencies"' in instr[deps_at] and '"drone"' in instr[deps_at], (
        "the drone extra is in the image"
    )
    copies = [ln for ln in instr[:deps_at] if ln.startswith("COPY ")]
    assert copies == ["COPY constraints.txt pyproject.toml ./"], copies
    code = [ln for ln in pip if "--no-deps" in ln]
    assert code and "--no-index" in code[0], "the code layer installs no dependency"
    assert instr.index(next(ln for ln in instr if "--no-deps" in ln)) > deps_at
    users = [ln.split()[1] for ln in instr if ln.startswith("USER ")]
    assert users and re.fullmatch(r"[1-9]\d*:[1-9]\d*", users[-1]), "a numeric non-root user"
    assert any(ln.startswith("HEALTHCHECK ") and "iarl-healthcheck" in ln for ln in instr)
    assert (
        instr[[i for i, ln in enumerate(instr) if ln.startswith("ENTRYPOINT")][-1]] == 'ENTRYPOINT ["iarl"]'
    )
    assert re.search(r"IARL_CACHE=/opt/iarl/cache", text)
    assert f"/usr/local/bin/{PAIR_ENTRYPOINT}" in text and "deploy/iarl-actor-pair.sh" in text
    assert f"/usr/local/bin/{LOGIN_ENTRYPOINT}" in text and "deploy/iarl-login.sh" in text
    assert "deploy/iarl-healthcheck.py /usr/local/bin/iarl-healthcheck" in text
    assert any("build-caches.sh" in ln and "type=cache" in ln for ln in instr)
    assert "mkdir -p /data/runs /data/spool" in text
    cache_cmds = dockerfile_cache_commands()
    verbs = [c[0] if c[0] != "gate" else "gate fit" for c in cache_cmds]
    assert verbs == ["scenarios", "gate fit"], verbs
    for argv in cache_cmds:
        build_parser().parse_args([a.replace('"$frames"', "5000") for a in argv])
    ignore = (DEPLOY / "Dockerfile.dockerignore").read_text().split()
    for needed in (
        "pyproject.toml",
        "constraints.txt",
        "README.md",
        "iarl/",
        "services/",
        "deploy/iarl-actor-pair.sh",
        "deploy/iarl-login.sh",
        "deploy/iarl-healthcheck.py",
        "deploy/build-caches.sh",
    ):
        assert f"!{needed}" in ignore, f"the build context must send {needed}"


def test_overrides_and_env_example():
    """The override files change what they say they change; .env.example lists the settings."""
    # compose's merge tags (!reset, !override) keep their value when read as plain YAML
    ci = yaml.safe_load(re.sub(r"!(reset|override)\b", "", OVERRIDES["ci"].read_text()))
    base = load_compose()["services"]
    for name, svc in ci["services"].items():
        # host networking only; the secrets service keeps the base file's none (it talks to no one)
        mode = svc.get("network_mode", base[name].get("network_mode"))
        assert mode == ("none" if name == "secrets" else "host"), (
            f"{name}: the CI test uses host networking only"
        )
    assert ci["services"]["actor"]["environment"]["IARL_ACTOR_SLOT_STRIDE"] == "10"
    assert ci["services"]["grafana"]["profiles"], "Grafana (no local build) is left out of the CI run"
    assert "stand-in" in OVERRIDES["ci"].read_text().lower()
    assert any("prometheus.ci.yml" in str(v) for v in ci["services"]["prometheus"]["volumes"])
    # the GPU override names the learner alone: its own image, its own torch index, the same command on cuda
    gpu_file = load_compose(path=OVERRIDES["gpu"])
    assert set(gpu_file["services"]) == {"learner"}, "the GPU override changes the learner alone"
    gpu = gpu_file["services"]["learner"]
    (dev,) = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert dev["driver"] == "nvidia" and dev["capabilities"] == ["gpu"]
    assert gpu["image"] != base["learner"]["image"] and set(gpu["build"]) == {"args"}
    assert set(gpu["build"]["args"]) == {"TORCH_INDEX_URL"}
    want = list(base["learner"]["command"])
    want[want.index("--device") + 1] = "cuda"
    assert gpu["command"] == want, "the GPU learner's command is the base one with --device cuda"
    example = (DEPLOY / ".env.example").read_text()
    names = {n for n, _op in variables(yaml.safe_load(COMPOSE.read_text()))}
    for n in names:
        assert n in example, f".env.example does not mention {n}"
    assert "deploy/.env" in (ROOT / ".gitignore").read_text().split()
