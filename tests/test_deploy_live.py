"""Deployment (deploy/): the compose cluster, live, without a Docker engine (scripts/ci_compose.sh runs the
compose file for real). The slow tests run the compose file's own service commands (after its `${VAR:-default}`
substitution, with sizes made small through those variables) as local processes on 127.0.0.1, with compose host
names mapped to loopback, container ports to free ports and named volumes to temporary folders: the cluster
trains and evaluates, runs secure by default, exports every metric the dashboard queries, and a real Prometheus
(Debian's `prometheus`, skipped where absent) scrapes it with deploy/prometheus/prometheus.yml rewritten the same
way. One `deployed` cluster serves every test. Every wait is bounded; every process is stopped by its PID in a
finally.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import urllib.error
import urllib.parse
import urllib.request

import pytest
from cluster_util import free_port, sample_value, try_scrape, wait_for
from deploy_util import (
    GATE_FRAMES,
    HEALTHCHECK,
    LOGIN_ENTRYPOINT,
    LOGIN_SCRIPT,
    PAIR_ENTRYPOINT,
    PAIR_SCRIPT,
    PROMETHEUS_YML,
    REPLICAS,
    SECRETS,
    SMALL,
    Process,
    child_env,
    dashboard_exprs,
    dashboard_metric_names,
    dockerfile_cache_commands,
    iarl_services,
    load_compose,
    localise,
    mavsdk_only_metric_names,
    metrics_ports,
    named_mounts,
    stop_all,
    yaml,
)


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
    # the "Real drones" row's metrics come from MAVSDK actors only, which this simulated cluster does not run
    # (tests/test_deploy_monitoring.py checks statically that the code defines them)
    drone_only = mavsdk_only_metric_names()
    assert drone_only and not drone_only & exported
    missing = sorted(dashboard_metric_names() - exported - drone_only)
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
