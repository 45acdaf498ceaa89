"""Deployment (deploy/): the scripts the image installs, run here with a stand-in `iarl` on PATH. The
healthcheck checks the metrics ports it is given; iarl-actor-pair names actor and expert alike, stops both and
exits with the actor's code; iarl-login and iarl-actor-pair add each service's own credentials from the secrets
service's folders (each replica claiming its own login slot), and the IARL_INSECURE=1 opt-out says so on every
start, never as a silent fallback.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import signal
import subprocess
import sys
from pathlib import Path

from cluster_util import free_port, wait_for
from deploy_util import (
    HEALTHCHECK,
    LOGIN_SCRIPT,
    PAIR_SCRIPT,
    login_flags,
    make_secrets,
)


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
    raw = log.read_text().splitlines()
    # both get the same fresh pair key (iarl/wire/pair_key.py), a file of this container alone
    keys = {m.group(1) for c in raw for m in [re.search(r" --pair-key (\S+)", c)] if m}
    assert len(keys) == 1 and sum(" --pair-key " in c for c in raw) == 2, raw
    calls = [re.sub(r" --pair-key \S+", "", c) for c in raw]
    assert any(
        c.startswith("expert serve --metrics-port 9103 --actor deploy-actor_3_x |pid") for c in calls
    ), calls
    assert any(c.startswith("actor --metrics-port 9102 --actor deploy-actor_3_x |pid") for c in calls), calls
    assert not Path(keys.pop()).exists()  # removed once the pair stopped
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
    # (each pair's own key, iarl/wire/pair_key.py, follows its name)
    calls = [
        re.sub(r" --pair-key \S+", "", c.split(" |pid")[0])
        for c in pair_log.read_text().splitlines()
        if "|pid" in c
    ]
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


def test_actor_pairs_leave_the_drones_login_slot_free(tmp_path):
    """With IARL_DRONE_SLOTS=1 (the compose file's default) the last login slot is a drone's: replicas claim the
    others and, those taken, exit 3 saying the last one is kept; the slot's lock is never taken, so a drone flies
    on its login whatever `--scale actor=N` says. A bad IARL_DRONE_SLOTS is one line and exit 2."""
    from deploy_util import COMPOSE, DRONE_SLOTS, SLOTS, load_compose

    compose = load_compose()
    assert compose["services"]["actor"]["environment"]["IARL_DRONE_SLOTS"] == str(DRONE_SLOTS) == "1"
    secrets = [str(a) for a in compose["services"]["secrets"]["command"]]
    assert int(secrets[secrets.index("--actors") + 1]) == SLOTS == 9, "8 replicas and a drone by default"
    assert "IARL_DRONE_SLOTS" in COMPOSE.read_text()

    root = tmp_path / "secrets"
    make_secrets(root, slots=3)
    log = tmp_path / "pairs.log"
    write_fake_iarl(tmp_path / "bin", log)
    base = {k: v for k, v in os.environ.items() if not k.startswith("IARL_")}
    env = dict(
        base,
        PATH=f"{tmp_path / 'bin'}{os.pathsep}{base['PATH']}",
        IARL_SECRETS_DIR=str(root),
        IARL_DRONE_SLOTS="1",
    )
    argv = ["bash", str(PAIR_SCRIPT), "expert", "serve", "--", "actor"]
    pairs = []
    try:
        for n in (1, 2):
            pairs.append(
                subprocess.Popen(
                    argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
                )
            )
            wait_for(lambda n=n: log.is_file() and log.read_text().count("|pid") == 2 * n, 10, f"pair {n}")
        third = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=20)
        assert third.returncode == 3, third.stderr
        assert (
            "all 2 actor replica slots" in third.stderr
            and "slots 2..2 of the 3 are kept for drones" in third.stderr
        )
        # nobody holds the drone's slot: its lock is free
        import fcntl

        fd = os.open(root / "actors" / "slot2.lock", os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
        bad = subprocess.run(
            argv, env=dict(env, IARL_DRONE_SLOTS="one"), capture_output=True, text=True, timeout=20
        )
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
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
    names = sorted({c.split("--actor ")[1].split()[0] for c in log.read_text().splitlines() if "|pid" in c})
    assert names == ["actor0", "actor1"], names
