"""Security of the cluster (issue 11), tried as an attacker would, with real processes over real Zenoh on
127.0.0.1 only: logins (an anonymous client or a wrong password cannot connect to a router started as `iarl up`
starts it) and per-role access (a valid actor login cannot deliver weights, answer another actor's expert,
publish on another actor's traj or ack, or obtain or spend another actor's grant). Every wait is bounded and
every process stopped by its PID."""

from __future__ import annotations

import stat
import time

import pytest
from cluster_util import Proc, free_port, wait_for
from security_util import (
    RUN,
    login,
    metric,
    processes,
    secure_router,
    sessions,
)

from iarl.wire import codec, keys
from iarl.wire import session as wire
from services.secrets import ensure_cluster_secrets
from services.up import Status, build_parser, router_command, service_commands

pytestmark = pytest.mark.slow


# --- credentials --------------------------------------------------------------------------------------------


def test_iarl_up_makes_private_per_role_credentials_and_resume_reuses_them(tmp_path) -> None:
    args = build_parser().parse_args(["--preset", "smoke", "--actors", "2"])
    s1 = ensure_cluster_secrets(tmp_path / "secrets", "r", ["actor0", "actor1"])
    assert stat.S_IMODE(s1.dir.stat().st_mode) == 0o700
    users = {i.user for i in s1.identities}
    assert users == {"learner", "actor0", "actor1", "expert0", "expert1", "evaluator", "watcher"}
    for path in [s1.usrpwd, s1.signing_key, s1.acl, *(s1.password_file(u) for u in users)]:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    passwords = {u: s1.password(u) for u in users}
    assert len(set(passwords.values())) == len(users)  # one secret per identity
    key = s1.signing_key.read_bytes()
    s2 = ensure_cluster_secrets(tmp_path / "secrets", "r", ["actor0", "actor1"])  # resume
    assert {u: s2.password(u) for u in users} == passwords and s2.signing_key.read_bytes() == key

    cmds = {n: argv for n, argv, _ in service_commands(args, "r", tmp_path, "tcp/127.0.0.1:7447", s1)}
    for name, user in (
        ("learner", "learner"),
        ("actor0", "actor0"),
        ("expert1", "expert1"),
        ("evaluator", "evaluator"),
    ):
        argv = cmds[name]
        assert argv[argv.index("--user") + 1] == user and "--password-file" in argv
        assert passwords[user] not in " ".join(argv)  # never on a command line (ps shows it)
    assert "--signing-key" in cmds["learner"]
    assert all("--learner-key" in cmds[n] for n in ("actor0", "actor1", "evaluator"))
    router = router_command(args, "tcp/127.0.0.1:7447", s1)
    assert "--usrpwd-file" in router and "--acl-file" in router
    # an insecure cluster says so in its status line
    assert "INSECURE" in Status(100, quiet=True, insecure=True).line()
    assert "INSECURE" not in Status(100, quiet=True).line()


def test_router_refuses_an_exposed_address_without_credentials(tmp_path) -> None:
    # refused before anything is bound: nothing listens off loopback
    p = Proc("router", ["router", "--listen", f"tcp/0.0.0.0:{free_port()}"], tmp_path)
    try:
        assert p.proc.wait(timeout=60) == 2
    finally:
        p.stop()
    lines = p.text().strip().splitlines()
    assert len(lines) == 1 and "without authentication" in lines[0] and "--insecure" in lines[0], lines


# --- logins and per-role access ---------------------------------------------------------------------------------


def test_anonymous_cannot_connect_and_an_actor_login_reaches_only_its_own_keys(tmp_path) -> None:
    with processes() as procs, sessions() as opened:
        secrets, ep = secure_router(tmp_path, procs, ["actor0", "actor1"])
        with pytest.raises(wire.SessionError):
            wire.open_session("client", [ep], connect_timeout_s=2.0)  # anonymous
        with pytest.raises(wire.SessionError):
            wire.open_session("client", [ep], connect_timeout_s=2.0, user="actor1", password="guess")
        learner, victim, attacker, expert0 = (
            login(ep, secrets, u) for u in ("learner", "actor0", "actor1", "expert0")
        )
        opened += [learner, victim, attacker, expert0]
        got: dict[str, list] = {"weights": [], "traj": [], "ack": [], "episode": []}
        victim.declare_subscriber(keys.weights(RUN), lambda s: got["weights"].append(s.payload.to_bytes()))
        victim.declare_subscriber(keys.ack(RUN, "actor0"), lambda s: got["ack"].append(s.payload.to_bytes()))
        learner.declare_subscriber(
            keys.traj_all(RUN), lambda s: got["traj"].append((str(s.key_expr), s.payload.to_bytes()))
        )
        learner.declare_subscriber(
            keys.episode_all(RUN), lambda s: got["episode"].append((str(s.key_expr), s.payload.to_bytes()))
        )
        learner.declare_queryable(
            keys.weights_latest(RUN), lambda q: (q.reply(q.key_expr, b"learner"), q.drop())
        )
        expert0.declare_queryable(
            keys.expert(RUN, "actor0"), lambda q: (q.reply(q.key_expr, b"expert0"), q.drop())
        )
        # the attacker's own answers, on the keys it would like to answer
        for key in ("**", keys.weights_latest(RUN), keys.expert(RUN, "actor0"), f"iarl/{RUN}/expert/*"):
            attacker.declare_queryable(key, lambda q: (q.reply(q.key_expr, b"forged"), q.drop()))

        # positive controls: what the roles may do arrives
        wait_for(
            lambda: (wire.put(learner, keys.weights(RUN), b"real"), got["weights"])[1],
            10,
            "the learner's weights",
        )
        wait_for(
            lambda: (wire.put(victim, keys.traj(RUN, "actor0"), b"mine"), got["traj"])[1],
            10,
            "actor0's own chunk",
        )
        wait_for(
            lambda: (wire.put(victim, keys.episode(RUN, "actor0"), b"my episode"), got["episode"])[1],
            10,
            "actor0's own episode end",
        )

        forged_keys = [
            keys.weights(RUN),
            "**",
            "iarl/**",
            f"iarl/{RUN}/*",
            f"iarl/{RUN}/weights/**",
            "iarl/*/weights",
        ]
        for key in forged_keys:
            wire.put(attacker, key, b"forged weights")
        wire.put(attacker, keys.traj(RUN, "actor0"), b"forged traj")
        wire.put(attacker, f"iarl/{RUN}/traj/*", b"forged traj")
        wire.put(attacker, keys.episode(RUN, "actor0"), b"forged episode")
        wire.put(attacker, f"iarl/{RUN}/episode/*", b"forged episode")
        wire.put(attacker, keys.ack(RUN, "actor0"), b"forged ack")
        wire.put(
            learner, keys.weights(RUN), b"real again"
        )  # sent after the forgeries: once here, they had their chance
        wait_for(lambda: b"real again" in got["weights"], 10, "the learner's second put")
        time.sleep(0.5)
        assert set(got["weights"]) == {b"real", b"real again"}, got["weights"]
        assert all(payload == b"mine" for _, payload in got["traj"]), got["traj"]
        assert all(payload == b"my episode" for _, payload in got["episode"]), got["episode"]
        assert got["ack"] == []

        # late joiners' weights/latest and the expert are answered by their rightful owners only
        answers = set()
        for _ in range(10):
            for reply in victim.get(keys.weights_latest(RUN), timeout=1.0):
                answers.add(reply.ok.payload.to_bytes() if reply.ok is not None else b"error")
            for reply in victim.get(keys.expert(RUN, "actor0"), timeout=1.0):
                answers.add(reply.ok.payload.to_bytes() if reply.ok is not None else b"error")
        assert answers == {b"learner", b"expert0"}, answers
        # and the attacker cannot even ask actor0's expert
        assert wire.query(attacker, keys.expert(RUN, "actor0"), timeout_s=1.0) in (None, b"forged")
        assert wire.query(attacker, f"iarl/{RUN}/expert/*", timeout_s=1.0) in (None, b"forged")


def test_an_actor_login_cannot_obtain_or_spend_another_actors_grant(tmp_path) -> None:
    lport = free_port()
    with processes() as procs, sessions() as opened:
        secrets, ep = secure_router(tmp_path, procs, ["actor0", "actor1"])
        procs.append(
            Proc(
                "learner",
                ["learner", "--algo", "ppo", "--preset", "smoke", "--iteration-frames", "100000",
                 "--grant-frames", "100", "--grant-lease", "600", "--threads", "1", "--run-dir", str(tmp_path / "run"),
                 "--signing-key", str(secrets.signing_key), "--metrics-port", str(lport), "--run", RUN,
                 "--connect", ep, *secrets.login("learner")],
                tmp_path,
            )
        )  # fmt: skip
        victim, attacker = login(ep, secrets, "actor0"), login(ep, secrets, "actor1")
        opened += [victim, attacker]

        def ask(session, key: str, actor: str, epoch: int = 0, flown: int = 0) -> codec.Grant | None:
            req = codec.encode_grant_request(codec.GrantRequest(actor, epoch, flown))
            data = wire.query(session, key, timeout_s=1.0, payload=req)
            return None if data is None else codec.decode_grant(data)

        # positive control: actor0 gets its first slice on its own key
        mine = wait_for(
            lambda: ask(victim, keys.grant(RUN, "actor0"), "actor0"), 120, "actor0's grant", procs
        )
        assert (mine.limit, mine.state) == (100, "open")

        # actor1's login reports actor0's slice as flown, to take actor0's next slice (or, silent, have it
        # written off): on actor0's key (the router refuses the query), on wildcards that include it (refused:
        # not included in grant/actor1), on the old shared key, and on its own key with actor0's name in the
        # payload (reaches the learner, which believes the key and refuses)
        spend = {"actor": "actor0", "epoch": mine.epoch, "flown": mine.limit}
        for key in (
            keys.grant(RUN, "actor0"),
            f"iarl/{RUN}/grant/*",
            f"iarl/{RUN}/grant/**",
            f"iarl/{RUN}/*/actor0",
            f"iarl/{RUN}/grant",
            f"iarl/{RUN}/**",
            "**",
            keys.grant(RUN, "actor1"),
        ):
            assert ask(attacker, key, **spend) is None, key
        wait_for(
            lambda: metric(lport, "iarl_rejected_total", kind="grant_request", reason="wrong_actor") >= 1,
            10,
            "the learner counting the request in another actor's name",
            procs,
        )
        # the attacker's own grant still works: the refusals were about the name, not the login
        own = ask(attacker, keys.grant(RUN, "actor1"), "actor1")
        assert own is not None and own.limit == 100

        # actor0's ledger is untouched: still 100 frames to fly, no second slice taken in its name
        again = ask(victim, keys.grant(RUN, "actor0"), "actor0", mine.epoch, 0)
        assert again is not None and (again.epoch, again.limit, again.state) == (mine.epoch, 100, "open")
        assert (
            metric(lport, "iarl_learner_frames_granted_total") == 200
        )  # one slice each, none to the attacker
        # only the own-key request reached the learner: every other one the router refused
        assert metric(lport, "iarl_rejected_total", kind="grant_request", reason="wrong_actor") == 1
