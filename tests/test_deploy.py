"""Deployment (deploy/): the compose file, the Dockerfile, the Zenoh router, Prometheus and Grafana configuration.

scripts/ci_compose.sh runs the compose file for real (a Docker engine, the image built, `--scale actor=2`). Here, without
an engine, the cluster is exercised by what it is made of: the static checks read the files; the slow tests run the compose file's own service commands (after its `${VAR:-default}` substitution,
with sizes made small through those variables) as local processes on 127.0.0.1, with compose host names mapped to
loopback, container ports to free ports and named volumes to temporary folders. A real Prometheus (Debian's `prometheus`, skipped where absent) scrapes that cluster with
deploy/prometheus/prometheus.yml rewritten the same way.

Every wait is bounded; every process is stopped by its PID in a finally.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from importlib import metadata
from pathlib import Path

import pytest
from cluster_util import free_port, sample_value, try_scrape, wait_for

yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read deploy/*.yml: pip install pyyaml")

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
DOCKERFILE = DEPLOY / "Dockerfile"
PAIR_SCRIPT = DEPLOY / "iarl-actor-pair.sh"
LOGIN_SCRIPT = DEPLOY / "iarl-login.sh"
HEALTHCHECK = DEPLOY / "iarl-healthcheck.py"
BUILD_CACHES = DEPLOY / "build-caches.sh"
OVERRIDES = {n: DEPLOY / f"docker-compose.{n}.yml" for n in ("ci", "gpu", "zenohd")}
PROMETHEUS_CI_YML = DEPLOY / "prometheus" / "prometheus.ci.yml"
RULES = DEPLOY / "prometheus" / "rules"
PROMETHEUS_YML = DEPLOY / "prometheus" / "prometheus.yml"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "iarl.json"
DATASOURCES = DEPLOY / "grafana" / "provisioning" / "datasources"
DASHBOARD_PROVIDERS = DEPLOY / "grafana" / "provisioning" / "dashboards"
ROUTER_JSON5 = DEPLOY / "zenoh" / "router.json5"

PAIR_ENTRYPOINT = "iarl-actor-pair"  # the name the Dockerfile installs deploy/iarl-actor-pair.sh under
LOGIN_ENTRYPOINT = "iarl-login"  # and deploy/iarl-login.sh
SECRETS = "/secrets"  # where the secrets service's volumes mount (IARL_SECRETS_DIR of the scripts)
SLOTS = 8  # IARL_ACTOR_SLOTS' default: actor logins made ahead for the replicas
ITERATION = 150  # frames per learner iteration in the live cluster: versions advance every few seconds
# what the live cluster overrides through the compose file's own variables; everything else keeps its default
SMALL = {
    "IARL_RUN": "deploytest",
    "IARL_PRESET": "smoke",
    "IARL_ITERATION_FRAMES": str(ITERATION),
    "IARL_EPOCHS": "1",
    "IARL_TOTAL_FRAMES": "10000000",
    "IARL_LEARNER_THREADS": "1",
    "IARL_EVAL_SCENES": "1",
}
REPLICAS = ("iarl-actor.1", "iarl-actor.2")  # container host names of two `--scale actor=2` replicas
GATE_FRAMES = "2500"  # the Dockerfile's GATE_FRAMES build argument, small here


# --- reading the compose file --------------------------------------------------------------------------------
_VAR = re.compile(r"\$(?:(\$)|\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}|([A-Za-z_][A-Za-z0-9_]*))")


def interpolate(value, env: dict[str, str]):
    """Compose's variable substitution (`$$`, `$VAR`, `${VAR}`, `${VAR:-default}`, `${VAR-default}`), applied to
    every string in a loaded compose document, with `env` as the environment."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        if m.group(1):
            return "$"
        name, op, default = m.group(2) or m.group(5), m.group(3), m.group(4) or ""
        have = env.get(name)
        if op == ":-":
            return have if have else default
        if op == "-":
            return default if have is None else have
        if op in (":?", "?"):
            if not have:
                raise AssertionError(f"compose variable {name} is required: {default}")
            return have
        return have or ""

    out = _VAR.sub(sub, value)
    assert "${" not in out, f"unsupported substitution in {value!r}"
    return out


def variables(doc) -> list[tuple[str, str | None]]:
    """(name, operator) of every variable reference in the raw compose document."""
    text = json.dumps(doc)
    return [(m.group(2) or m.group(5), m.group(3)) for m in _VAR.finditer(text) if not m.group(1)]


def load_compose(env: dict[str, str] | None = None, path: Path = COMPOSE) -> dict:
    """The compose document after substitution; a required variable (`${VAR:?...}`, a secret such as Grafana's
    admin password) gets a placeholder unless `env` sets it."""
    raw = yaml.safe_load(path.read_text())
    required = {n: f"required-{n.lower()}" for n, op in variables(raw) if op in (":?", "?")}
    return interpolate(raw, {**required, **(env or {})})


def one_shot(compose: dict) -> set[str]:
    """The one-shot services: those another service waits to complete (the secrets service)."""
    return {
        dep
        for s in compose["services"].values()
        for dep, cond in (s.get("depends_on") or {}).items()
        if cond.get("condition") == "service_completed_successfully"
    }


def iarl_services(compose: dict) -> dict[str, dict]:
    """The long-running services that run the iarl image (its ENTRYPOINT is `iarl`)."""
    return {
        n: s
        for n, s in compose["services"].items()
        if ("build" in s or s["image"].startswith("iarl:")) and n not in one_shot(compose)
    }


def login_flags(role: str, slot: int = 0, secrets: str = SECRETS) -> list[str]:
    """The credentials deploy/iarl-login.sh (router, learner, evaluator) and deploy/iarl-actor-pair.sh (expert,
    actor of slot `slot`) add in the secure default; test_login_scripts_add_each_services_own_credentials checks
    the scripts against this."""
    return {
        "router": ["--usrpwd-file", f"{secrets}/router/usrpwd.txt", "--acl-file", f"{secrets}/router/acl.json5"],
        "learner": ["--user", "learner", "--password-file", f"{secrets}/learner/learner.pw",
                    "--signing-key", f"{secrets}/learner/learner.key"],
        "evaluator": ["--user", "evaluator", "--password-file", f"{secrets}/evaluator/evaluator.pw",
                      "--learner-key", f"{secrets}/evaluator/learner.pub"],
        "expert": ["--user", f"expert{slot}", "--password-file", f"{secrets}/actors/expert{slot}.pw"],
        "actor": ["--user", f"actor{slot}", "--password-file", f"{secrets}/actors/actor{slot}.pw",
                  "--learner-key", f"{secrets}/actors/learner.pub"],
    }[role]  # fmt: skip


def iarl_commands(name: str, svc: dict, slot: int = 0) -> list[tuple[str, list[str]]]:
    """(role, argv after `iarl`) of every iarl process a service's container runs, as its entrypoint script
    runs it in the secure default: one with its login (iarl-login), or for the pair entrypoint the expert and the
    actor of login slot `slot`, each with its login and the `--actor actor<slot>` the script appends."""
    command = [str(a) for a in svc["command"]]
    entrypoint = svc.get("entrypoint")
    if entrypoint is None:
        return [(name, command)]
    if entrypoint == [LOGIN_ENTRYPOINT]:
        return [(name, command + login_flags(command[0]))]
    assert entrypoint == [PAIR_ENTRYPOINT], f"{name}: unexpected entrypoint {entrypoint}"
    cut = command.index("--")
    actor = ["--actor", f"actor{slot}"]
    return [
        ("expert", command[:cut] + login_flags("expert", slot) + actor),
        ("actor", command[cut + 1 :] + login_flags("actor", slot) + actor),
    ]


def flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def metrics_ports(svc_name: str, svc: dict) -> dict[int, str]:
    """{container metrics port: role} of a service."""
    return {int(flag(argv, "--metrics-port")): role for role, argv in iarl_commands(svc_name, svc)}


def named_mounts(svc: dict, compose: dict) -> dict[str, str]:
    """{container path: volume name} of a service's named-volume mounts."""
    out = {}
    for v in svc.get("volumes", []):
        source, target = str(v).split(":")[:2]
        if source in (compose.get("volumes") or {}):
            out[target] = source
    return out


# --- the static checks ---------------------------------------------------------------------------------------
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
    readme = (DEPLOY / "README.md").read_text()
    names = {n for n, _op in variables(yaml.safe_load(COMPOSE.read_text()))}
    missing = sorted(n for n in names if n not in readme)
    assert not missing, f"deploy/README.md does not mention {missing}"


def test_compose_cluster_is_secure_by_default():
    """As `iarl up`: logins, per-role access rules and signed weights unless IARL_INSECURE=1 says otherwise; the
    credentials made per cluster by the one-shot secrets service, each service mounting only its own part."""
    from iarl.cli import build_parser
    from services.secrets import PARTS

    raw = yaml.safe_load(COMPOSE.read_text())
    compose = load_compose()
    services = compose["services"]
    assert "--insecure" not in json.dumps(raw), "no service is insecure by default"
    parser = build_parser()
    # the secrets service: every part, one volume each, under the folder the scripts read; no network
    sec = services["secrets"]
    args = parser.parse_args([str(a) for a in sec["command"]])
    assert args.verb == "secrets" and args.run == flag(
        iarl_commands("learner", services["learner"])[0][1], "--run"
    )
    assert args.actors == SLOTS and args.split == SECRETS and args.out == f"{SECRETS}/all"
    assert sec["network_mode"] == "none" and "networks" not in sec
    sec_mounts = named_mounts(sec, compose)
    assert sec_mounts == {f"{SECRETS}/all": "secrets", **{f"{SECRETS}/{p}": f"secrets-{p}" for p in PARTS}}
    assert not any(str(v).endswith(":ro") for v in sec["volumes"])  # it writes them
    part_of = {"router": "router", "learner": "learner", "evaluator": "evaluator", "actor": "actors"}
    for name, svc in services.items():
        mounts = {t: v for t, v in named_mounts(svc, compose).items() if v.startswith("secrets")}
        if name == "secrets":
            continue
        if name not in part_of:  # Prometheus, Grafana
            assert not mounts, f"{name} mounts credentials"
            continue
        part = part_of[name]
        # its own part, read-only, and nothing else (the master volume only in the secrets service)
        assert mounts == {f"{SECRETS}/{part}": f"secrets-{part}"}, (name, mounts)
        assert f"secrets-{part}:{SECRETS}/{part}:ro" in svc["volumes"], name
        assert svc["environment"]["IARL_INSECURE"] == "0", f"{name}: secure unless IARL_INSECURE=1"
        assert svc["depends_on"]["secrets"]["condition"] == "service_completed_successfully", name
        for role, argv in iarl_commands(name, svc):
            # every credential it is given lies in its own part
            paths = [a for a in argv if a.startswith(SECRETS + "/")]
            assert paths and all(p.startswith(f"{SECRETS}/{part}/") for p in paths), (name, role, paths)
            args = parser.parse_args(argv)
            if role in ("learner", "evaluator", "actor", "expert"):
                assert args.user and args.password_file and args.password is None, (name, role)
            if role == "learner":
                assert args.signing_key
            if role in ("evaluator", "actor"):
                assert args.learner_key, f"{name} ({role}) must load only signed weights"
    assert "IARL_INSECURE" in raw["services"]["router"]["environment"]
    assert raw["x-iarl"]["environment"]["IARL_INSECURE"] == "${IARL_INSECURE:-0}"
    # the image makes the mount points, owned by the services' user, so a new volume is theirs and 0700
    text = DOCKERFILE.read_text()
    for part in ("all", *PARTS):
        assert f"{SECRETS}/{part}" in text
    assert "chown -R 10001:10001 /secrets" in text and "chmod 0700 /secrets/all" in text
    # the official router image's override: the same logins and rules, from the config the secrets service makes
    zenohd = yaml.safe_load(re.sub(r"!reset\b", "", OVERRIDES["zenohd"].read_text()))["services"]
    assert zenohd["router"]["command"] == ["-c", f"{SECRETS}/router/zenohd.json5"]
    zsec = parser.parse_args([str(a) for a in interpolate(zenohd["secrets"]["command"], {})])
    assert zsec.split == SECRETS and zsec.zenohd_config == "/etc/zenoh/router.json5"
    assert "./zenoh/router.json5:/etc/zenoh/router.json5:ro" in zenohd["secrets"]["volumes"]


def test_prometheus_scrapes_every_metrics_port_by_service_name():
    compose = load_compose()
    services = compose["services"]
    config = yaml.safe_load(PROMETHEUS_YML.read_text())
    scraped: set[tuple[str, int]] = set()
    for job in config["scrape_configs"]:
        targets = [t for sc in job.get("static_configs", []) for t in sc["targets"]]
        for host_port in targets:
            host, port = host_port.rsplit(":", 1)
            scraped.add((host, int(port)))
        for sd in job.get("dns_sd_configs", []):
            assert sd["type"] == "A", "one A record per scaled replica"
            for host in sd["names"]:
                scraped.add((host, int(sd["port"])))
        assert targets or job.get("dns_sd_configs"), f"job {job['job_name']} scrapes nothing"
    wanted = {(n, p) for n, s in iarl_services(compose).items() for p in metrics_ports(n, s)}
    wanted.add(("localhost", 9090))  # Prometheus itself
    assert scraped == wanted, f"scraped {sorted(scraped)}, exported {sorted(wanted)}"
    # Prometheus listens where Grafana's data source points
    assert "--web.listen-address=0.0.0.0:9090" in services["prometheus"]["command"]
    assert any(v.endswith(":/etc/prometheus/prometheus.yml:ro") for v in services["prometheus"]["volumes"])


def test_grafana_provisioning_points_at_prometheus_and_the_dashboard():
    compose = load_compose()
    grafana = compose["services"]["grafana"]
    mounts = {str(v).split(":")[0]: str(v).split(":")[1] for v in grafana["volumes"]}
    assert mounts["./grafana/provisioning"] == "/etc/grafana/provisioning"
    sources = [
        d for f in sorted(DATASOURCES.glob("*.yml")) for d in yaml.safe_load(f.read_text())["datasources"]
    ]
    assert len(sources) == 1 and sources[0]["type"] == "prometheus"
    url = urllib.parse.urlsplit(sources[0]["url"])
    assert url.hostname == "prometheus" and url.port == 9090
    providers = [
        p
        for f in sorted(DASHBOARD_PROVIDERS.glob("*.yml"))
        for p in yaml.safe_load(f.read_text())["providers"]
    ]
    assert [p["options"]["path"] for p in providers] == [mounts["./grafana/dashboards"]]
    dash = json.loads(DASHBOARD.read_text())
    uid = sources[0]["uid"]
    panels = [p for p in dash["panels"] if p["type"] != "row"]
    assert panels
    for p in panels:
        assert p["datasource"]["uid"] == uid, f"panel {p['title']}: data source"
        assert p["targets"] and all(t["expr"] for t in p["targets"]), f"panel {p['title']}: no query"
    names = dashboard_metric_names()
    for wanted in (
        "iarl_eval_r_nt", "iarl_eval_r_iat", "iarl_eval_ir", "iarl_eval_collision_rate", "iarl_actor_frames_per_second",
        "iarl_learner_policy_loss", "iarl_learner_value_loss", "iarl_learner_imitation_loss", "iarl_learner_kl",
        "iarl_learner_beta", "iarl_learner_policy_lag", "iarl_learner_queue_depth", "iarl_rejected_total",
    ):  # fmt: skip
        assert wanted in names, f"the dashboard lacks {wanted}"


def dashboard_exprs() -> list[tuple[str, str]]:
    dash = json.loads(DASHBOARD.read_text())
    return [(p["title"], t["expr"]) for p in dash["panels"] if p["type"] != "row" for t in p["targets"]]


def dashboard_metric_names() -> set[str]:
    return {n for _title, expr in dashboard_exprs() for n in re.findall(r"\biarl_[a-z0-9_]+", expr)}


def test_dockerfile_layers_builds_the_caches_and_runs_iarl_unprivileged():
    from iarl.cli import build_parser

    text = DOCKERFILE.read_text()
    lines = re.sub(r"\\\n", " ", text).splitlines()
    instr = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
    # the base: a Debian 12 image with Python 3.11, by default the one built from Debian's packages
    assert re.search(r"^ARG BASE_IMAGE=iarl-base:bookworm$", text, re.M)
    assert "iarl-base:bookworm" in (ROOT / "scripts" / "build_base_images.sh").read_text()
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
        build_parser().parse_args([a.replace('"$frames"', "1000") for a in argv])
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


def dockerfile_cache_commands() -> list[list[str]]:
    """The `iarl ...` commands that deploy/build-caches.sh (the Dockerfile's cache step) runs, in order."""
    cmds = []
    for line in BUILD_CACHES.read_text().splitlines():
        argv = shlex.split(line, posix=False) if line.strip().startswith("iarl ") else []
        if argv:
            cmds.append(argv[1:])
    return cmds


def test_healthcheck_checks_the_metrics_ports_it_is_given(tmp_path):
    from prometheus_client import start_http_server

    port = free_port()
    start_http_server(port, addr="127.0.0.1")
    ok = subprocess.run(
        [sys.executable, str(HEALTHCHECK), str(port)], capture_output=True, text=True, timeout=30
    )
    assert ok.returncode == 0 and f"ok {port}" in ok.stdout, ok.stdout + ok.stderr
    bad = subprocess.run(
        [sys.executable, str(HEALTHCHECK), str(free_port())], capture_output=True, text=True, timeout=30
    )
    assert bad.returncode == 1, bad.stdout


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
    gpu = yaml.safe_load(OVERRIDES["gpu"].read_text())["services"]["learner"]
    (dev,) = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert dev["driver"] == "nvidia" and dev["capabilities"] == ["gpu"]
    example = (DEPLOY / ".env.example").read_text()
    names = {n for n, _op in variables(yaml.safe_load(COMPOSE.read_text()))}
    for n in names:
        assert n in example, f".env.example does not mention {n}"
    assert "deploy/.env" in (ROOT / ".gitignore").read_text().split()


def test_router_config_is_valid_for_zenoh_and_matches_the_python_clients():
    import zenoh

    from iarl.wire import session as wire

    config = zenoh.Config.from_file(str(ROUTER_JSON5))  # the same config crate as zenohd 1.10.2
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/rx/max_message_size")) == wire.DEFAULT_MAX_MESSAGE_BYTES
    rest = json.loads(config.get_json("plugins/rest/http_port"))
    assert rest.startswith("127.0.0.1:"), "the REST plugin must stay on the container's loopback"
    # the commented-out access control is what `iarl router --learner-user learner` generates
    text = ROUTER_JSON5.read_text()
    block = re.search(r"^  // access_control: \{\n(.*?)^  // \},\n", text, re.M | re.S)
    assert block, "router.json5 documents an access_control section"
    acl_text = "{" + "\n".join(ln.split("//", 1)[1] for ln in block.group(1).splitlines()) + "}"
    config.insert_json5("access_control", acl_text)
    acl = json.loads(config.get_json("access_control"))
    users = acl["subjects"][0]["usernames"] + ["learner"]
    generated = zenoh.Config()  # normalised by the same parser, which fills in the optional fields
    generated.insert_json5("access_control", json.dumps(wire.learner_only_weights_acl(["learner"], users)))
    assert acl == json.loads(generated.get_json("access_control"))
    auth = re.search(r"^    // auth: \{\n(.*?)^    // \},\n", text, re.M | re.S)
    assert auth and "dictionary_file" in auth.group(1)


def test_prometheus_config_passes_promtool():
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip(
            "promtool (Debian package prometheus) is not installed: scripts/ci_prometheus.sh installs it"
        )
    for config in (PROMETHEUS_YML, PROMETHEUS_CI_YML):
        r = subprocess.run(
            [promtool, "check", "config", str(config)], capture_output=True, text=True, timeout=30
        )
        assert r.returncode == 0, r.stdout + r.stderr
    rules = sorted(RULES.glob("*.yml"))
    r = subprocess.run(
        [promtool, "check", "rules", *map(str, rules)], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_alert_rules_and_the_ci_prometheus_config_match_the_deploy_config():
    main, ci = (yaml.safe_load(p.read_text()) for p in (PROMETHEUS_YML, PROMETHEUS_CI_YML))
    assert main["rule_files"] == ci["rule_files"] == ["/etc/prometheus/rules/*.yml"]
    assert [j["job_name"] for j in main["scrape_configs"]] == [j["job_name"] for j in ci["scrape_configs"]]
    compose = load_compose()
    mounts = compose["services"]["prometheus"]["volumes"]
    assert "./prometheus/rules:/etc/prometheus/rules:ro" in mounts
    alerts = {
        r["alert"]: r
        for f in RULES.glob("*.yml")
        for g in yaml.safe_load(f.read_text())["groups"]
        for r in g["rules"]
    }
    assert {
        "IarlLearnerStalled",
        "IarlActorDown",
        "IarlInterventionRateRising",
        "IarlRejectionsRising",
    } <= set(alerts)
    jobs = {j["job_name"] for j in main["scrape_configs"]}
    for name, rule in alerts.items():  # every metric and job a rule names exists
        for metric in re.findall(r"\biarl_[a-z0-9_]+", rule["expr"]):
            assert metric in dashboard_metric_names() | {"iarl_learner_version"}, f"{name}: {metric}"
        for job in re.findall(r'job=~?"([^"]+)"', rule["expr"]):
            assert set(job.split("|")) <= jobs, f"{name}: job {job}"


def write_fake_iarl(bin_dir: Path, log: Path) -> None:
    bin_dir.mkdir(parents=True, exist_ok=True)
    fake = bin_dir / "iarl"
    fake.write_text(
        "#!/usr/bin/env bash\n"
        f'echo "$* |pid $$" >> {shlex.quote(str(log))}\n'
        f"trap 'echo \"term $1\" >> {shlex.quote(str(log))}; exit 0' TERM\n"
        'if [ "$1" = actor ] && [ -n "${FAKE_ACTOR_EXIT:-}" ]; then sleep 0.2; exit "$FAKE_ACTOR_EXIT"; fi\n'
        "for _ in $(seq 600); do sleep 0.05; done\n"
    )
    fake.chmod(0o755)


def test_actor_pair_names_actor_and_expert_alike_and_stops_both(tmp_path):
    log = tmp_path / "calls.log"
    write_fake_iarl(tmp_path / "bin", log)
    # the insecure cluster without a slots folder (the image run on its own): named after the host name
    env = dict(
        os.environ,
        PATH=f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}",
        HOSTNAME="deploy-actor.3 x",
        IARL_INSECURE="1",
        IARL_SECRETS_DIR=str(tmp_path / "no-secrets"),
    )
    env.pop("IARL_ACTOR_NAME", None)
    argv = [
        "bash",
        str(PAIR_SCRIPT),
        "expert",
        "serve",
        "--metrics-port",
        "9103",
        "--",
        "actor",
        "--metrics-port",
        "9102",
    ]
    p = subprocess.Popen(
        argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        wait_for(lambda: log.is_file() and log.read_text().count("|pid") == 2, 10, "both processes to start")
        os.kill(p.pid, signal.SIGTERM)
        assert p.wait(timeout=10) == 0  # asked to stop: the actor's exit code
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5)
    calls = log.read_text().splitlines()
    assert any(
        c.startswith("expert serve --metrics-port 9103 --actor deploy-actor_3_x |pid") for c in calls
    ), calls
    assert any(c.startswith("actor --metrics-port 9102 --actor deploy-actor_3_x |pid") for c in calls), calls
    assert sorted(c for c in calls if c.startswith("term")) == ["term actor", "term expert"]

    # the actor exiting on its own takes the expert down and gives the container the actor's exit code
    log.unlink()
    env2 = dict(env, FAKE_ACTOR_EXIT="3", IARL_ACTOR_NAME="drone-7")
    r = subprocess.run(argv, env=env2, capture_output=True, text=True, timeout=20)
    assert r.returncode == 3
    calls = log.read_text().splitlines()
    assert any(c.startswith("actor --metrics-port 9102 --actor drone-7 ") for c in calls)
    assert "term expert" in calls
    bad = subprocess.run(
        ["bash", str(PAIR_SCRIPT), "expert", "serve"], env=env, capture_output=True, text=True, timeout=10
    )
    assert bad.returncode == 2 and "usage" in bad.stderr


def make_secrets(root: Path, slots: int = 2, zenohd: bool = False):
    """What the compose file's secrets service makes, in `root` (its /secrets)."""
    from services.secrets import ensure_cluster_secrets, split_for_services

    s = ensure_cluster_secrets(root / "all", SMALL["IARL_RUN"], [f"actor{i}" for i in range(slots)])
    split_for_services(s, root, zenohd_config=ROUTER_JSON5 if zenohd else None)
    return s


def test_secrets_service_gives_each_kind_of_service_only_its_own_part(tmp_path):
    import stat

    from services.secrets import PARTS

    root = tmp_path / "secrets"
    s = make_secrets(root, slots=3, zenohd=True)
    parts = {p: sorted(f.name for f in (root / p).iterdir()) for p in PARTS}
    assert parts == {
        "router": ["acl.json5", "usrpwd.txt", "zenohd.json5"],
        "learner": ["learner.key", "learner.pw"],
        "evaluator": ["evaluator.pw", "learner.pub"],
        "actors": sorted(
            ["learner.pub"] + [f"{r}{k}.pw" for r in ("actor", "expert") for k in range(3)]
            + [f"slot{k}.lock" for k in range(3)]
        ),
    }  # fmt: skip
    for d in [root / "all", *(root / p for p in PARTS)]:
        assert stat.S_IMODE(d.stat().st_mode) == 0o700, d
        for f in d.iterdir():
            if f.name != "learner.pub" or d.name != "all":
                assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    for p in PARTS:
        for f in (root / p).iterdir():
            if f.suffix in (".pw", ".key", ".pub"):
                assert f.read_bytes() == (s.dir / f.name).read_bytes(), f
    # a second run (compose runs the one-shot service on every `up`) keeps passwords, keys and the locks' inodes
    before = {f: (f.stat().st_ino, f.read_bytes()) for p in PARTS for f in (root / p).iterdir()}
    make_secrets(root, slots=3, zenohd=True)
    assert {f: (f.stat().st_ino, f.read_bytes()) for f in before} == before

    # the official router image's config: the logins and the access rules on, the rest as router.json5
    import zenoh

    from iarl.wire import session as wire

    config = zenoh.Config.from_file(str(root / "router" / "zenohd.json5"))
    assert json.loads(config.get_json("access_control/enabled")) is True
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == f"{root}/router/usrpwd.txt"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    port = free_port()
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    router = zenoh.open(config)
    try:
        ep = f"tcp/127.0.0.1:{port}"
        with pytest.raises(wire.SessionError):
            wire.open_session("client", [ep], connect_timeout_s=2.0)  # anonymous
        actor = wire.open_session(
            "client", [ep], connect_timeout_s=5.0, user="actor2", password=s.password("actor2")
        )
        actor.close()
    finally:
        router.close()


def write_quick_iarl(bin_dir: Path, log: Path) -> None:
    """An `iarl` that records its arguments and exits at once (for the exec of iarl-login)."""
    bin_dir.mkdir(parents=True, exist_ok=True)
    fake = bin_dir / "iarl"
    fake.write_text(f'#!/usr/bin/env bash\necho "$*" >> {shlex.quote(str(log))}\n')
    fake.chmod(0o755)


def test_login_scripts_add_each_services_own_credentials_and_insecure_says_so(tmp_path):
    root = tmp_path / "secrets"
    make_secrets(root, slots=2)
    log = tmp_path / "calls.log"
    write_quick_iarl(tmp_path / "quick", log)
    base = {k: v for k, v in os.environ.items() if not k.startswith("IARL_")}
    env = dict(base, PATH=f"{tmp_path / 'quick'}{os.pathsep}{base['PATH']}", IARL_SECRETS_DIR=str(root))
    for verb in ("router", "learner", "evaluator"):
        log.unlink(missing_ok=True)
        r = subprocess.run(
            ["bash", str(LOGIN_SCRIPT), verb, "--flag", "x"],
            env=env,
            capture_output=True,
            text=True,
            timeout=20,
        )
        assert r.returncode == 0 and r.stderr == "", r.stderr
        assert log.read_text().split() == [verb, "--flag", "x", *login_flags(verb, secrets=str(root))]
    # the opt-out: no credentials (the router --insecure), said on every start
    for verb, want in (("router", ["router", "--insecure"]), ("learner", ["learner"])):
        log.unlink(missing_ok=True)
        r = subprocess.run(
            ["bash", str(LOGIN_SCRIPT), verb], env=dict(env, IARL_INSECURE="1"), capture_output=True, text=True,
            timeout=20,
        )  # fmt: skip
        assert r.returncode == 0 and log.read_text().split() == want
        assert r.stderr.startswith("iarl-login: INSECURE cluster (IARL_INSECURE=1)"), r.stderr
    # never a silent fallback: a missing file, or an opt-out that is not exactly 1, is one line and exit 2
    for extra in ({"IARL_SECRETS_DIR": str(tmp_path / "empty")}, {"IARL_INSECURE": "yes"}):
        log.unlink(missing_ok=True)
        r = subprocess.run(
            ["bash", str(LOGIN_SCRIPT), "learner"], env=dict(env, **extra), capture_output=True, text=True,
            timeout=20,
        )  # fmt: skip
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and not log.exists(), r.stderr

    # the actor pairs: each replica claims its own slot and logs in as it; none left is exit code 3
    pair_log = tmp_path / "pairs.log"
    write_fake_iarl(tmp_path / "bin", pair_log)
    penv = dict(env, PATH=f"{tmp_path / 'bin'}{os.pathsep}{base['PATH']}", IARL_ACTOR_SLOT_STRIDE="10")
    argv = ["bash", str(PAIR_SCRIPT), "expert", "serve", "--metrics-port", "9103", "--", "actor", "--metrics-port",
            "9102"]  # fmt: skip
    pairs = []
    try:
        for n in (1, 2):
            pairs.append(
                subprocess.Popen(
                    argv, env=penv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
                )
            )
            wait_for(
                lambda n=n: pair_log.is_file() and pair_log.read_text().count("|pid") == 2 * n,
                10,
                f"pair {n}",
            )
        third = subprocess.run(argv, env=penv, capture_output=True, text=True, timeout=20)
        assert third.returncode == 3 and "slots" in third.stderr and "taken" in third.stderr, third.stderr
        forced = subprocess.run(
            argv, env=dict(penv, IARL_ACTOR_NAME="drone-7"), capture_output=True, text=True, timeout=20
        )
        assert forced.returncode == 2 and "IARL_INSECURE=1" in forced.stderr, forced.stderr
    finally:
        for p in pairs:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGTERM)
        for p in pairs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
    calls = [c.split(" |pid")[0] for c in pair_log.read_text().splitlines() if "|pid" in c]
    for k in (0, 1):
        ports = {"expert": str(9103 + 10 * k), "actor": str(9102 + 10 * k)}
        for role in ("expert", "actor"):
            head = ["expert", "serve"] if role == "expert" else ["actor"]
            want = [
                *head,
                "--metrics-port",
                ports[role],
                *login_flags(role, k, str(root)),
                "--actor",
                f"actor{k}",
            ]
            assert " ".join(want) in calls, (want, calls)


# --- the live cluster: the compose commands as local processes -----------------------------------------------
class Process:
    """A child in its own session with its log in `log_dir`; stopped by PID (SIGTERM, then SIGKILL of its group)."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, env: dict[str, str], cwd: Path) -> None:
        self.name, self.argv = name, argv
        self.log = log_dir / f"{name}.log"
        self._f = self.log.open("ab")
        self.proc = subprocess.Popen(
            argv, stdout=self._f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, cwd=cwd,
            start_new_session=True,
        )  # fmt: skip

    def alive(self) -> bool:
        return self.proc.poll() is None

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def terminate(self) -> None:
        if self.alive():
            os.kill(self.proc.pid, signal.SIGTERM)

    def stop(self, timeout: float = 20.0) -> int | None:
        """SIGTERM, then past `timeout` SIGKILL to its process group (its id is this child's PID; a pair's
        processes are in it) while the child still lives."""
        self.terminate()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=timeout)
        if self.alive():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        self._f.close()
        return self.proc.returncode


def stop_all(procs: list[Process], timeout: float = 20.0) -> None:
    """SIGTERM every one at once, then wait for each against one deadline (SIGKILL past it)."""
    for p in procs:
        p.terminate()
    end = time.monotonic() + timeout
    for p in procs:
        p.stop(timeout=max(0.1, end - time.monotonic()))


def child_env(extra: dict[str, str], bin_dir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("IARL_")}
    env.update(PYTHONUNBUFFERED="1", PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}")
    env.update(extra)
    return env


def localise(argv: list[str], router_port: int, ports: dict[int, int], mounts: dict[str, Path]) -> list[str]:
    """A container's argv on this machine: the router endpoint on loopback, metrics ports on free ports,
    named-volume paths in temporary folders."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a == "--metrics-port":
            out += [a, str(ports[int(argv[i + 1])])]
            i += 2
            continue
        m = re.fullmatch(r"tcp/router:7447", a)
        if m:
            a = f"tcp/127.0.0.1:{router_port}"
        for target, local in mounts.items():
            if a == target or a.startswith(target + "/"):
                a = str(local) + a[len(target) :]
        out.append(a)
        i += 1
    return out


@pytest.fixture(scope="module")
def deployed(tmp_path_factory):
    """The compose cluster as local processes, secure as its default: the secrets service's command, then iarl
    router, learner and evaluator through iarl-login, two actor replicas (each one iarl-actor-pair: actor + expert
    of the login slot it claims). Yields what the tests need to look at it."""
    root = tmp_path_factory.mktemp("deploy")
    logs, cache, work, bin_dir = root / "logs", root / "cache", root / "work", root / "bin"
    for d in (logs, cache, work, bin_dir):
        d.mkdir()
    # `iarl` on PATH for the pair script: this interpreter's iarl.cli
    wrapper = bin_dir / "iarl"
    wrapper.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m iarl.cli "$@"\n')
    wrapper.chmod(0o755)
    compose = load_compose(SMALL)
    services = iarl_services(compose)
    # the Dockerfile's ENV, and where the secrets service's volumes are (the scripts' IARL_SECRETS_DIR)
    secrets_dir = root / "secrets"
    image_env = {"IARL_CACHE": str(cache), "OMP_NUM_THREADS": "1", "IARL_SECRETS_DIR": str(secrets_dir)}
    # the image's cache, built by the Dockerfile's own commands (a small G). The scenes are deterministic and
    # keyed by the configs that shape them: this machine's copy, where there is one, saves their generation.
    from iarl.config import cache_dir

    for scenes in cache_dir().glob("scenarios-*.json"):
        shutil.copy(scenes, cache / scenes.name)
    for argv in dockerfile_cache_commands():
        argv = [a.replace('"$frames"', GATE_FRAMES) for a in argv]
        r = subprocess.run(
            [sys.executable, "-m", "iarl.cli", *argv], env=child_env(image_env, bin_dir), cwd=work,
            capture_output=True, text=True, timeout=240,
        )  # fmt: skip
        assert r.returncode == 0, f"iarl {shlex.join(argv)} failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    assert len(list(cache.glob("gate-*.json"))) == 1  # the default gate, keyed by its configs

    router_port = free_port()
    # a named volume is a temporary folder; the secrets volumes lie where their mount points say, under
    # secrets_dir, as they do under /secrets in the containers
    volumes = {v: root / "volumes" / v for v in compose["volumes"]}
    for target, v in named_mounts(compose["services"]["secrets"], compose).items():
        volumes[v] = secrets_dir / target.removeprefix(SECRETS + "/")
    for d in volumes.values():
        d.mkdir(parents=True)
    sec = compose["services"]["secrets"]
    sec_mounts = {SECRETS: secrets_dir} | {t: volumes[v] for t, v in named_mounts(sec, compose).items()}
    r = subprocess.run(
        [sys.executable, "-m", "iarl.cli", *localise([str(a) for a in sec["command"]], 0, {}, sec_mounts)],
        env=child_env(image_env, bin_dir), cwd=work, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, f"the secrets service failed:\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}"
    instances = [("learner", None), *(("actor", r) for r in REPLICAS), ("evaluator", None)]
    procs: dict[str, Process] = {}
    ports: dict[str, dict[int, int]] = {}
    argvs: dict[str, list[list[str]]] = {}
    try:
        # the compose file's router command, listening on loopback
        ports["router"] = {p: free_port() for p in metrics_ports("router", services["router"])}
        router_cmd = localise(
            [str(a) for a in services["router"]["command"]], router_port, ports["router"], {}
        )
        router_cmd[router_cmd.index("--listen") + 1] = f"tcp/127.0.0.1:{router_port}"
        assert services["router"]["entrypoint"] == [LOGIN_ENTRYPOINT]
        router_env = {k: str(v) for k, v in services["router"].get("environment", {}).items()}
        procs["router"] = Process(
            "router", ["bash", str(LOGIN_SCRIPT), *router_cmd], logs, child_env({**image_env, **router_env}, bin_dir),
            work,
        )  # fmt: skip
        wait_for(
            lambda: procs["router"].alive() and "listening" in procs["router"].text(), 30, "the router",
            [procs["router"]],
        )  # fmt: skip
        for service, replica in instances:
            svc = services[service]
            key = service if replica is None else replica
            ports[key] = {p: free_port() for p in metrics_ports(service, svc)}
            mounts = {t: volumes[v] for t, v in named_mounts(svc, compose).items()}
            env = child_env(
                {**image_env, **{k: str(v) for k, v in svc.get("environment", {}).items()}}, bin_dir
            )
            command = localise([str(a) for a in svc["command"]], router_port, ports[key], mounts)
            if svc.get("entrypoint") == [PAIR_ENTRYPOINT]:
                env["HOSTNAME"] = replica  # what Docker sets in each replica's container
                argv = ["bash", str(PAIR_SCRIPT), *command]
            elif svc.get("entrypoint") == [LOGIN_ENTRYPOINT]:
                argv = ["bash", str(LOGIN_SCRIPT), *command]
            else:
                argv = [sys.executable, "-m", "iarl.cli", *command]
            argvs[key] = command
            procs[key] = Process(key, argv, logs, env, work)
        yield {
            "root": root,
            "compose": compose,
            "procs": procs,
            "ports": ports,
            "argvs": argvs,
            "volumes": volumes,
            "run_dir": volumes["runs"] / "runs" / SMALL["IARL_RUN"],
            "router_port": router_port,
            "secrets_dir": secrets_dir,
        }
    finally:
        stop_all([p for n, p in procs.items() if n != "router"])
        stop_all([p for n, p in procs.items() if n == "router"])


def wait_live(predicate, timeout: float, what: str, procs: list[Process]):
    """wait_for, failing at once with its log when one of `procs` has exited."""

    def check():
        dead = [p for p in procs if not p.alive()]
        if dead:
            p = dead[0]
            raise AssertionError(
                f"{p.name} exited with {p.proc.returncode} while waiting for {what}:\n{p.text()[-3000:]}"
            )
        return predicate()

    return wait_for(check, timeout, what, procs)


def replica_name(cluster, replica: str) -> str:
    """The name a replica's pair took (its login slot's actor<k>), from the line iarl-actor-pair logs."""
    proc = cluster["procs"][replica]
    text = wait_live(
        lambda: (m := re.search(r"actor and expert named (\S+)", proc.text())) and m.group(1), 30,
        f"{replica}'s name", [proc],
    )  # fmt: skip
    return text


def learner_version(cluster) -> float | None:
    m = try_scrape(cluster["ports"]["learner"][9100])
    return None if m is None else sample_value(m, "iarl_learner_version")


@pytest.mark.slow
def test_compose_commands_train_and_evaluate_as_local_processes(deployed):
    procs = list(deployed["procs"].values())
    wait_live(
        lambda: (v := learner_version(deployed)) is not None and v >= 2, 240, "learner version >= 2", procs
    )
    run_dir = deployed["run_dir"]
    assert (run_dir / "checkpoints" / "latest.pt").is_file(), "checkpoints go to the runs volume"
    eval_file = run_dir / "eval.jsonl"
    wait_live(lambda: eval_file.is_file() and eval_file.read_text().strip(), 180, "a first evaluation", procs)
    row = json.loads(eval_file.read_text().splitlines()[0])
    assert {"version", "r_nt", "r_iat", "ir", "collision_rate_nt"} <= set(row)
    assert 0.0 <= row["ir"] <= 1.0 and row["n_scenes"] == 1
    evaluator_port = deployed["ports"]["evaluator"][9101]
    wait_live(
        lambda: (m := try_scrape(evaluator_port)) and (sample_value(m, "iarl_eval_evaluations") or 0) >= 1,
        30,
        "the evaluator's iarl_eval_evaluations_total",
        procs,
    )
    # every replica flies as the login slot it claimed (two replicas, two slots), and its own expert answers it
    names = {replica: replica_name(deployed, replica) for replica in REPLICAS}
    assert sorted(names.values()) == ["actor0", "actor1"], names
    for replica in REPLICAS:
        name = names[replica]
        actor_port, expert_port = deployed["ports"][replica][9102], deployed["ports"][replica][9103]
        wait_live(
            lambda p=actor_port, n=name: (
                (m := try_scrape(p)) and (sample_value(m, "iarl_actor_frames", actor=n) or 0) > 0
            ),
            120, f"{replica} flying as {name}", procs,
        )  # fmt: skip
        m = try_scrape(expert_port)
        assert m and (sample_value(m, "iarl_expert_queries", actor=name) or 0) > 0, (
            f"{name}'s expert answered"
        )
    # the compose healthchecks pass against the running services
    # (on this machine given the local ports: in a container it finds them in the processes' command lines)
    for key, svc_name in [
        ("router", "router"),
        ("learner", "learner"),
        *((r, "actor") for r in REPLICAS),
        ("evaluator", "evaluator"),
    ]:
        assert deployed["compose"]["services"][svc_name]["healthcheck"]["test"] == ["CMD", "iarl-healthcheck"]
        local = [str(p) for p in deployed["ports"][key].values()]
        r = subprocess.run(
            [sys.executable, str(HEALTHCHECK), *local], capture_output=True, text=True, timeout=20
        )
        assert r.returncode == 0, f"{key}: healthcheck failed: {r.stdout[-1000:]}"
    for name, p in deployed["procs"].items():
        assert p.alive(), f"{name} exited:\n{p.text()[-3000:]}"


@pytest.mark.slow
def test_compose_cluster_runs_secure_by_default(deployed):
    """The compose commands as they run: the router refuses an anonymous session and a wrong password, and lets
    an actor slot's login reach its own keys only; the learner signs what the followers load."""
    from iarl.wire import codec, keys
    from iarl.wire import session as wire

    procs = list(deployed["procs"].values())
    wait_live(
        lambda: (v := learner_version(deployed)) is not None and v >= 1, 240, "learner version >= 1", procs
    )
    ep = f"tcp/127.0.0.1:{deployed['router_port']}"
    with pytest.raises(wire.SessionError):
        wire.open_session("client", [ep], connect_timeout_s=2.0)
    with pytest.raises(wire.SessionError):
        wire.open_session("client", [ep], connect_timeout_s=2.0, user="actor0", password="guess")
    actors = deployed["secrets_dir"] / "actors"
    # a free slot's login (the replicas hold 0 and 1) gets signed weights, and no grant in another's name
    s = wire.open_session(
        "client",
        [ep],
        connect_timeout_s=5.0,
        user="actor7",
        password=(actors / "actor7.pw").read_text().strip(),
    )
    try:
        from iarl.wire.signing import Verifier

        w = codec.decode_weights(wire.query(s, keys.weights_latest(SMALL["IARL_RUN"]), timeout_s=5.0))
        assert w.sig is not None and w.run == SMALL["IARL_RUN"]
        assert Verifier(actors / "learner.pub").valid(
            w.sig, codec.weights_signed_bytes(w.run, w.version, w.hash)
        )
        req = codec.encode_grant_request(codec.GrantRequest("actor0", 0, 0))
        assert wire.query(s, keys.grant(SMALL["IARL_RUN"], "actor0"), timeout_s=1.0, payload=req) is None
    finally:
        s.close()
    for name in ("router", "learner", "evaluator", *REPLICAS):
        assert "INSECURE" not in deployed["procs"][name].text(), name


def exported_names(port: int) -> set[str]:
    """Every series name an endpoint can export: its samples' names, and each family's standard suffixes (a
    labelled counter has no sample until its first increment, e.g. iarl_rejected_total)."""
    from prometheus_client.parser import text_string_to_metric_families

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        text = r.read().decode()
    suffixes = {
        "counter": ("_total",),
        "histogram": ("_bucket", "_sum", "_count"),
        "summary": ("_sum", "_count"),
    }
    names = set()
    for fam in text_string_to_metric_families(text):
        # a gauge's series is its name; a counter's ends in _total (its family name alone matches no series)
        names.update(fam.name + s for s in suffixes.get(fam.type, ("",)))
        names.update(s.name for s in fam.samples)
    return names


@pytest.mark.slow
def test_every_dashboard_metric_is_exported_by_a_service(deployed):
    exported: set[str] = set()
    for key, by_port in deployed["ports"].items():
        for port in by_port.values():
            wait_live(
                lambda p=port: try_scrape(p), 60, f"{key} metrics on {port}", list(deployed["procs"].values())
            )
            exported |= exported_names(port)
    missing = sorted(dashboard_metric_names() - exported)
    assert not missing, f"the dashboard queries metrics no service exports: {missing}"


def local_prometheus_config(cluster, prom_port: int) -> dict:
    """deploy/prometheus/prometheus.yml with the same jobs, for loopback: each compose target becomes the local
    port of that service's process; a DNS-discovered service becomes the list of its replicas."""
    config = yaml.safe_load(PROMETHEUS_YML.read_text())
    config["global"] = {"scrape_interval": "1s", "scrape_timeout": "1s", "evaluation_interval": "1s"}
    replicas = {"actor": list(REPLICAS)}

    def local(host: str, port: int) -> list[str]:
        if host == "localhost" and port == 9090:
            return [f"127.0.0.1:{prom_port}"]
        keys = replicas.get(host, [host])
        return [f"127.0.0.1:{cluster['ports'][k][port]}" for k in keys]

    for job in config["scrape_configs"]:
        targets = []
        for sc in job.pop("static_configs", []):
            for t in sc["targets"]:
                host, port = t.rsplit(":", 1)
                targets += local(host, int(port))
        for sd in job.pop("dns_sd_configs", []):
            for host in sd["names"]:
                targets += local(host, int(sd["port"]))
        job["static_configs"] = [{"targets": targets}]
    return config


def prom_query(port: int, query: str) -> dict:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": query})
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as e:
        return json.loads(e.read())


@pytest.mark.slow
def test_real_prometheus_scrapes_the_cluster_with_the_deploy_config(deployed):
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.skip(
            "the prometheus binary is not installed (Debian package prometheus; scripts/ci_prometheus.sh)"
        )
    root = deployed["root"] / "prometheus"
    root.mkdir()
    port = free_port()
    config = local_prometheus_config(deployed, port)
    (root / "prometheus.yml").write_text(yaml.safe_dump(config))
    argv = [
        binary, f"--config.file={root / 'prometheus.yml'}", f"--storage.tsdb.path={root / 'data'}",
        f"--web.listen-address=127.0.0.1:{port}", "--log.level=warn",
    ]  # fmt: skip
    prom = Process("prometheus", argv, root, dict(os.environ), root)
    procs = [prom, *deployed["procs"].values()]
    try:

        def ready() -> bool:
            if not prom.alive():
                raise AssertionError(f"prometheus exited:\n{prom.text()[-3000:]}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/-/ready", timeout=2) as r:
                    return r.status == 200
            except OSError:
                return False

        wait_live(ready, 60, "prometheus ready", procs)

        def series(query: str):
            r = prom_query(port, query)
            return r.get("data", {}).get("result") if r.get("status") == "success" else None

        learner = wait_live(
            lambda: series("iarl_learner_version"), 60, "the learner's series in Prometheus", procs
        )
        assert learner[0]["metric"]["job"] == "iarl-learner"
        evaluator = wait_live(lambda: series("iarl_eval_r_nt"), 60, "the evaluator's series", procs)
        assert evaluator[0]["metric"]["job"] == "iarl-evaluator"

        def all_up():
            up = series("up")
            jobs = {j["job_name"] for j in config["scrape_configs"]}
            n = sum(len(j["static_configs"][0]["targets"]) for j in config["scrape_configs"])
            if not up or len(up) < n or any(s["value"][1] != "1" for s in up):
                return None
            return {s["metric"]["job"] for s in up} == jobs and up

        up = wait_live(all_up, 60, "every target up", procs)
        assert {s["metric"]["job"] for s in up} == {
            "iarl-router",
            "iarl-learner",
            "iarl-evaluator",
            "iarl-actor",
            "iarl-expert",
            "prometheus",
        }
        actors = series("iarl_actor_frames_total")
        assert {s["metric"]["actor"] for s in actors or []} <= {"actor0", "actor1"}
        # and every dashboard query is valid PromQL for a real server
        for title, expr in dashboard_exprs():
            r = prom_query(port, expr.replace("$actor", ".*"))
            assert r.get("status") == "success", f"panel {title!r}: {expr}: {r.get('error')}"
    finally:
        prom.stop()
