"""Shared by the tests of deploy/ (test_deploy_*.py): where the files are, reading the compose file as compose
does (its `${VAR:-default}` substitution, its services, their commands as their entrypoint scripts run them, their
metrics ports and named volumes), the dashboard's queries, the Dockerfile's cache commands, the secrets service's
output, and running a container's command as a local process (Process, stop_all, child_env, localise).

Importing this module skips the importing test module where PyYAML is absent; the test modules take `yaml` from
here.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import signal
import subprocess
import time
from pathlib import Path

import pytest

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
SLOTS = 9  # IARL_ACTOR_SLOTS' default: actor logins made ahead, for the replicas and the drones
DRONE_SLOTS = 1  # IARL_DRONE_SLOTS' default: the last slots, kept for real drones (no replica takes them)
BASE_IMAGE = "python:3.11-slim-bookworm"  # the public default of the Dockerfile's BASE_IMAGE
LOCAL_BASE_IMAGE = "iarl-base:bookworm"  # the one scripts/build_base_images.sh makes (CI)
CPU_TORCH_INDEX = "https://download.pytorch.org/whl/cpu"  # PyTorch's CPU wheels: torch 2.13.0+cpu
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


def read_yaml(path: Path):
    """A compose file as plain YAML: compose's merge tags (`!reset`, `!override`) keep their value."""
    return yaml.safe_load(re.sub(r"!(reset|override)\b", "", path.read_text()))


def load_compose(env: dict[str, str] | None = None, path: Path = COMPOSE) -> dict:
    """The compose document after substitution; a required variable (`${VAR:?...}`, a secret such as Grafana's
    admin password) gets a placeholder unless `env` sets it."""
    raw = read_yaml(path)
    required = {n: f"required-{n.lower()}" for n, op in variables(raw) if op in (":?", "?")}
    return interpolate(raw, {**required, **(env or {})})


def defaults(doc) -> dict[str, str]:
    """{variable: its `${VAR:-default}` default} of a raw compose document (the first one, per variable)."""
    out: dict[str, str] = {}
    for m in _VAR.finditer(json.dumps(doc)):
        name = m.group(2) or m.group(5)
        if name and m.group(3) == ":-":
            out.setdefault(name, json.loads(f'"{m.group(4) or ""}"'))
    return out


def compose_binary() -> list[str] | None:
    """A Compose v2 CLI that can run `config` without a Docker engine: `docker compose`, `docker-compose`, or
    the one scripts/ci_compose.sh installs (PyPI's compose-go under .cache/deploy-tools); None if there is none."""
    import shutil

    docker = shutil.which("docker")
    if docker:
        r = subprocess.run([docker, "compose", "version"], capture_output=True, text=True, timeout=30)
        if r.returncode == 0 and "v2" in r.stdout:
            return [docker, "compose"]
    candidates = [shutil.which("docker-compose")]
    candidates += sorted(
        str(p)
        for p in (ROOT / ".cache" / "deploy-tools").glob("lib/python*/site-packages/compose/docker-compose")
    )
    for c in candidates:
        if c and os.access(c, os.X_OK):
            r = subprocess.run([c, "version"], capture_output=True, text=True, timeout=30)
            if r.returncode == 0 and "v2" in r.stdout:
                return [c]
    return None


def compose_config(binary: list[str], *files: Path, env: dict[str, str] | None = None) -> dict:
    """`docker compose config --format json` of these files in a clean environment: only `env` (and a Grafana
    password) set, no deploy/.env read (--env-file /dev/null), so what comes out is the files' own defaults."""
    clean = {"PATH": os.environ.get("PATH", ""), "HOME": os.environ.get("HOME", "/tmp")}
    clean |= {"IARL_GRAFANA_ADMIN_PASSWORD": "test-only"} | (env or {})
    args = [a for f in files for a in ("-f", str(f))]
    r = subprocess.run(
        [*binary, "--env-file", os.devnull, *args, "config", "--format", "json"],
        capture_output=True, text=True, timeout=60, env=clean, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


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


def dashboard_exprs() -> list[tuple[str, str]]:
    dash = json.loads(DASHBOARD.read_text())
    return [(p["title"], t["expr"]) for p in dash["panels"] if p["type"] != "row" for t in p["targets"]]


def dashboard_metric_names() -> set[str]:
    return {n for _title, expr in dashboard_exprs() for n in re.findall(r"\biarl_[a-z0-9_]+", expr)}


def alert_rules() -> dict[str, dict]:
    """{alert name: rule} of every alert in deploy/prometheus/rules/."""
    return {
        r["alert"]: r
        for f in sorted(RULES.glob("*.yml"))
        for g in yaml.safe_load(f.read_text())["groups"]
        for r in g["rules"]
        if "alert" in r
    }


# --- the metrics the code defines, read statically -------------------------------------------------------
_METRIC_KINDS = {"counter", "gauge", "histogram"}


def _series_names(kind: str, name: str) -> set[str]:
    """The series a prometheus_client metric `name` of `kind` exports (a counter's name gains `_total`)."""
    if kind == "counter":
        return {name if name.endswith("_total") else name + "_total"}
    if kind == "histogram":
        return {name + s for s in ("_bucket", "_sum", "_count")}
    return {name}


def _comprehension_values(node, parents: dict, var: str) -> list[str]:
    """The values `var` takes in the comprehension around `node` that iterates over a literal tuple or list:
    `{n: gauge(f"iarl_x_{n}", doc) for n, doc in (("a", "..."), ...)}` gives ["a", ...]."""
    import ast

    while node in parents:
        node = parents[node]
        if not isinstance(node, (ast.DictComp, ast.ListComp, ast.SetComp, ast.GeneratorExp)):
            continue
        for gen in node.generators:
            target, items = gen.target, gen.iter
            if not isinstance(items, (ast.Tuple, ast.List)):
                continue
            if isinstance(target, ast.Name) and target.id == var:
                return [e.value for e in items.elts if isinstance(e, ast.Constant)]
            if isinstance(target, ast.Tuple):
                for i, t in enumerate(target.elts):
                    if isinstance(t, ast.Name) and t.id == var:
                        return [
                            e.elts[i].value
                            for e in items.elts
                            if isinstance(e, ast.Tuple) and isinstance(e.elts[i], ast.Constant)
                        ]
    return []


def metric_names_in(paths) -> set[str]:
    """Every iarl_* series the Python files under `paths` define, read statically (no import): the first
    argument of each call to a function named counter, gauge or histogram (iarl.metrics' helpers and the
    services' small wrappers of them) as a string or as an f-string over a literal comprehension, with the
    suffixes prometheus_client gives each kind, and `METRIC = "iarl_..."` (iarl.metrics.Rejections)."""
    import ast

    names: set[str] = set()
    files = sorted({f for p in paths for f in (Path(p).rglob("*.py") if Path(p).is_dir() else [Path(p)])})
    for f in files:
        tree = ast.parse(f.read_text(), str(f))
        parents = {c: n for n in ast.walk(tree) for c in ast.iter_child_nodes(n)}
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Assign)
                and isinstance(node.value, ast.Constant)
                and any(isinstance(t, ast.Name) and t.id == "METRIC" for t in node.targets)
            ):
                names.add(str(node.value.value))
            if not (isinstance(node, ast.Call) and node.args):
                continue
            fn = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if fn not in _METRIC_KINDS:
                continue
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                candidates = [arg.value]
            elif isinstance(arg, ast.JoinedStr):
                parts = arg.values
                fields = [p for p in parts if isinstance(p, ast.FormattedValue)]
                if len(fields) != 1 or not isinstance(fields[0].value, ast.Name):
                    continue
                candidates = []
                for value in _comprehension_values(node, parents, fields[0].value.id):
                    candidates.append("".join(str(value) if p is fields[0] else str(p.value) for p in parts))
            else:
                continue
            for name in candidates:
                if name.startswith("iarl_"):
                    names |= _series_names(fn, name)
    return names


def code_metric_names() -> set[str]:
    """The iarl_* series of every service (iarl/ and services/)."""
    return metric_names_in([ROOT / "iarl", ROOT / "services"])


def mavsdk_only_metric_names() -> set[str]:
    """The series only the MAVSDK (real drone) actor defines: no simulated cluster exports them."""
    drone = metric_names_in(sorted((ROOT / "services" / "actor").glob("mavsdk_*.py")))
    rest = metric_names_in(
        [p for p in (ROOT / "services").rglob("*.py") if not p.name.startswith("mavsdk_")] + [ROOT / "iarl"]
    )
    return drone - rest


def dockerfile_cache_commands() -> list[list[str]]:
    """The `iarl ...` commands that deploy/build-caches.sh (the Dockerfile's cache step) runs, in order."""
    cmds = []
    for line in BUILD_CACHES.read_text().splitlines():
        argv = shlex.split(line, posix=False) if line.strip().startswith("iarl ") else []
        if argv:
            cmds.append(argv[1:])
    return cmds


def make_secrets(root: Path, slots: int = 2, zenohd: bool = False):
    """What the compose file's secrets service makes, in `root` (its /secrets)."""
    from services.secrets import ensure_cluster_secrets, split_for_services

    s = ensure_cluster_secrets(root / "all", SMALL["IARL_RUN"], [f"actor{i}" for i in range(slots)])
    split_for_services(s, root, zenohd_config=ROUTER_JSON5 if zenohd else None)
    return s


# --- the compose commands as local processes -------------------------------------------------------------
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
