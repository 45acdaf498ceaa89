"""Security of a live cluster (issue 11), with real processes over real Zenoh on 127.0.0.1 only: signed weights
(unsigned, wrongly signed and far-ahead versions refused and counted, every service over mutual TLS), a live
learner fed poisoned chunks and a flood of 4 MiB puts, an expert flooded by another identity, and exactly once
across a learner SIGKILL (acked seqs = seqs in the checkpoint on disk). Every wait is bounded and every process
stopped by its PID."""

from __future__ import annotations

import datetime
import json
import os
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from cluster_util import Proc, free_port, try_scrape, wait_for, wait_port
from security_util import (
    RUN,
    chunk,
    login,
    metric,
    mutated_chunk,
    processes,
    rss_bytes,
    secure_router,
    sessions,
)

from iarl.wire import codec, keys
from iarl.wire import session as wire
from iarl.wire.signing import Signer, generate_keypair

pytestmark = pytest.mark.slow


# --- TLS, mTLS and signed weights -------------------------------------------------------------------------------


def make_ca(d: Path, name: str):
    """A private CA (EC P-256), as the openssl commands of deploy/README.md make one."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(True, False, False, False, False, True, True, False, False), critical=True
        )
        .sign(key, hashes.SHA256())
    )
    path = d / f"{name}.pem"
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return path, cert, key


def issue(d: Path, ca, cn: str) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 / localhost signed by `ca` (server and client use)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    _, ca_cert, ca_key = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    import ipaddress

    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    cert_path, key_path = d / f"{cn}.crt", d / f"{cn}.key"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    os.chmod(key_path, 0o600)
    return cert_path, key_path


def test_every_service_over_mtls_and_only_learner_signed_weights_in_reach_load(
    tmp_path, default_gate
) -> None:
    pki = tmp_path / "pki"
    pki.mkdir()
    ca = make_ca(pki, "iarl-ca")
    other = make_ca(pki, "other-ca")
    router_cert, router_key = issue(pki, ca, "router")
    client_cert, client_key = issue(pki, ca, "client")
    rogue_cert, rogue_key = issue(pki, other, "rogue")
    tls_flags = ["--tls-ca", str(ca[0]), "--tls-cert", str(client_cert), "--tls-key", str(client_key)]
    tls = {
        "root_ca_certificate": str(ca[0]),
        "connect_certificate": str(client_cert),
        "connect_private_key": str(client_key),
        "enable_mtls": True,
    }
    ports = {n: free_port() for n in ("learner", "actor0", "evaluator", "expert0")}
    with processes() as procs, sessions() as opened:
        secrets, ep = secure_router(
            tmp_path,
            procs,
            ["actor0"],
            ["--tls-cert", str(router_cert), "--tls-key", str(router_key), "--tls-ca", str(ca[0]), "--mtls"],
        )
        common = ["--run", RUN, "--connect", ep, *tls_flags]
        key = ["--learner-key", str(secrets.learner_pub)]
        procs.append(
            Proc(
                "learner",
                ["learner", "--algo", "ppo", "--preset", "smoke", "--iteration-frames", "100", "--epochs", "1",
                 "--total-frames", "100000", "--threads", "1", "--run-dir", str(tmp_path / "run"),
                 "--signing-key", str(secrets.signing_key), "--metrics-port", str(ports["learner"]),
                 *common, *secrets.login("learner")],
                tmp_path,
            )
        )  # fmt: skip
        procs.append(
            Proc(
                "actor0",
                ["actor", "--actor", "actor0", "--algo", "ppo", "--metrics-port", str(ports["actor0"]),
                 *common, *secrets.login("actor0"), *key],
                tmp_path,
            )
        )  # fmt: skip
        procs.append(
            Proc(
                "expert0",
                ["expert", "serve", "--actor", "actor0", "--metrics-port", str(ports["expert0"]),
                 *common, *secrets.login("expert0")],
                tmp_path,
            )
        )  # fmt: skip
        procs.append(
            Proc(
                "evaluator",
                ["evaluator", "--scenes", "1", "--every", "1000", "--out", str(tmp_path / "eval.jsonl"),
                 "--metrics-port", str(ports["evaluator"]), *common, *secrets.login("evaluator"), *key],
                tmp_path,
            )
        )  # fmt: skip
        watcher = login(ep, secrets, "watcher", tls=tls)
        opened.append(watcher)

        def alive() -> bool:
            return all(wire.alive_names(watcher, RUN, r) for r in ("learner", "actor", "expert", "evaluator"))

        wait_for(alive, 120, "every service's liveliness over mTLS", procs)
        wait_for(
            lambda: metric(ports["actor0"], "iarl_actor_frames_total", actor="actor0") > 0,
            120,
            "actor0 flying",
            procs,
        )

        # a client whose CA is another one cannot verify the router; one with a certificate of another CA is
        # refused by the router (mTLS), even with a valid login
        with pytest.raises(wire.SessionError, match="TLS"):
            login(ep, secrets, "watcher", tls={"root_ca_certificate": str(other[0])})
        with pytest.raises(wire.SessionError):
            login(
                ep,
                secrets,
                "watcher",
                tls=tls | {"connect_certificate": str(rogue_cert), "connect_private_key": str(rogue_key)},
            )
        bad = Proc(
            "bad-ca-actor",
            ["actor", "--actor", "actor0", "--algo", "ppo", "--run", RUN, "--connect", ep, "--connect-timeout", "2",
             "--tls-ca", str(other[0]), *secrets.login("actor0")],
            tmp_path,
        )  # fmt: skip
        procs.append(bad)
        assert bad.proc.wait(timeout=120) == 2
        errors = [ln for ln in bad.text().splitlines() if "error" in ln.lower()]
        assert len(errors) == 1 and "TLS" in errors[0], bad.text()[-2000:]

        # A stolen learner login, without the signing key: correctly encoded weights, unsigned, signed by
        # another key, and signed by the real key with a version far ahead
        thief = login(ep, secrets, "learner", tls=tls)
        opened.append(thief)
        runner_shapes = {}
        from iarl.config import ModelConfig
        from iarl.policy.model import PolicyRunner

        tensors = PolicyRunner(ModelConfig(), "chunk").export_weights()
        runner_shapes = {k: np.full(v.shape, 0.5, np.float32) for k, v in tensors.items()}
        generate_keypair(tmp_path / "other.key", tmp_path / "other.pub")
        real = Signer(secrets.signing_key).sign
        # ahead of the actor's version, so each forgery reaches its check (an older one is a silent repeat): the
        # learner may have trained many versions while G was being fitted, and trains ~2 per second here
        ahead = int(metric(ports["learner"], "iarl_learner_version")) + 500
        forged = {
            "unsigned": codec.encode_weights(ahead, runner_shapes),
            "bad_signature": codec.encode_weights(
                ahead, runner_shapes, run=RUN, sign=Signer(tmp_path / "other.key").sign
            ),
            "wrong_run": codec.encode_weights(ahead, runner_shapes, run="another", sign=real),
            "version_jump": codec.encode_weights(2**62, runner_shapes, run=RUN, sign=real),
        }

        def counted(port: int, reason: str) -> float:
            return metric(port, "iarl_rejected_total", kind="weights", reason=reason)

        def all_counted() -> bool:
            for payload in forged.values():
                wire.put(thief, keys.weights(RUN), payload)
            return all(counted(p, r) >= 1 for p in (ports["actor0"], ports["evaluator"]) for r in forged)

        wait_for(all_counted, 60, "every forgery rejected and counted by the actor and the evaluator", procs)
        held = metric(ports["actor0"], "iarl_actor_weights_version", actor="actor0")
        assert held < ahead
        # not pinned: the learner's next real version still loads
        wait_for(
            lambda: metric(ports["actor0"], "iarl_actor_weights_version", actor="actor0") >= max(1, held + 1),
            180,
            "actor0 loading the learner's next version after the forgeries",
            procs,
        )
        assert metric(ports["actor0"], "iarl_actor_weights_version", actor="actor0") < ahead
        for p in procs[:-1]:
            assert p.alive(), p.text()[-2000:]


# --- a live learner fed poison and floods -----------------------------------------------------------------------


def test_poisoned_chunks_and_a_flood_of_4mib_puts_do_not_break_a_live_learner(tmp_path) -> None:
    mport = free_port()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with processes() as procs, sessions() as opened:
        procs.append(Proc("router", ["router", "--listen", ep], tmp_path))
        wait_port(port, 20, procs[-1])
        # 30 epochs on 100 frames: an update of a few seconds, long enough to flood during it
        learner = Proc(
            "learner",
            ["learner", "--algo", "iarl", "--preset", "smoke", "--iteration-frames", "100", "--epochs", "30",
             "--total-frames", "100000", "--threads", "1", "--max-lag", "100", "--run-dir", str(tmp_path / "run"),
             "--metrics-port", str(mport), "--run", RUN, "--connect", ep],
            tmp_path,
        )  # fmt: skip
        procs.append(learner)
        s = wire.open_session("client", [ep], connect_timeout_s=3.0)
        opened.append(s)
        states: list[str] = []
        s.declare_subscriber(
            keys.status(RUN, "learner"), lambda m: states.append(json.loads(m.payload.to_bytes())["state"])
        )
        wait_for(lambda: states, 120, "the learner's status", procs)
        pub = wire.declare_publisher(s, keys.traj(RUN, "a0"))
        level = [1] * 15
        for _ in range(4):
            level = [level] * 15
        unknown = msgpack.unpackb(codec.encode_chunk(chunk("a0", 10**6)), raw=False) | {"junk": [level] * 4}
        poison = {
            "out_of_range": [
                mutated_chunk("a0", 10**6 + 1, "reward", 3e38),
                mutated_chunk("a0", 10**6 + 2, "logp", -1e4),
            ],
            "unknown_field": [msgpack.packb(unknown, use_bin_type=True)],
        }
        seq = 0

        def version() -> int:
            return int(metric(mport, "iarl_learner_version"))

        for target in (1, 2):
            for payloads in poison.values():
                for p in payloads:
                    pub.put(p)
            for _ in range(4):  # 4 good chunks of 25 frames: one iteration
                pub.put(codec.encode_chunk(chunk("a0", seq, version=version(), seed=seq)))
                seq += 1
            wait_for(lambda t=target: version() >= t, 120, f"version {target} despite the poison", procs)
        for reason, payloads in poison.items():
            assert metric(mport, "iarl_rejected_total", kind="traj", reason=reason) >= 2 * len(payloads), (
                reason
            )
        w = codec.decode_weights(wire.query(s, keys.weights_latest(RUN), timeout_s=5.0))  # finite=True inside
        assert w.version >= 2 and all(np.isfinite(t).all() for t in w.tensors.values())

        # 400 puts of 4 MiB (1.6 GB) during an update: the ingest queue keeps at most --queue-mb (128 MiB)
        base = rss_bytes(learner.pid)
        states.clear()
        for _ in range(4):
            pub.put(codec.encode_chunk(chunk("a0", seq, version=version(), seed=seq)))
            seq += 1
        wait_for(lambda: "updating" in states, 60, "the next update", procs)
        junk = msgpack.packb(b"\0" * (codec.MAX_BYTES["traj"] - 64), use_bin_type=True)
        assert len(junk) <= codec.MAX_BYTES["traj"]
        peak = [base]
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                peak[0] = max(peak[0], rss_bytes(learner.pid))
                time.sleep(0.02)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        t0 = time.monotonic()
        for _ in range(400):
            pub.put(junk)
        wait_for(
            lambda: metric(mport, "iarl_learner_queue_depth") == 0 and "collecting" in states[-1:],
            120,
            "the flood drained",
            procs,
        )
        done.set()
        sampler.join(timeout=5)
        growth = peak[0] - base
        print(f"learner RSS {base / 2**20:.0f} MiB, peak {peak[0] / 2**20:.0f} MiB (+{growth / 2**20:.0f} MiB) "
              f"under 400 x 4 MiB puts in {time.monotonic() - t0:.1f}s; queue drops "
              f"{metric(mport, 'iarl_learner_queue_dropped_total'):.0f}")  # fmt: skip
        assert growth < 256 * 2**20, growth  # the 128 MiB queue plus zenoh's and the allocator's slack
        assert metric(mport, "iarl_learner_queue_dropped_total") > 0  # the byte bound did the work
        assert learner.alive()
        wait_for(lambda: version() >= 3, 120, "training after the flood", procs)


# --- the expert under a query flood -----------------------------------------------------------------------------


def _ask_under_flood(ask, threads, stop, first_qid: int, seconds: float = 8.0):
    """Start the flood's `threads`, ask the expert (`ask(qid)`) one query after the other for `seconds`, stop the
    flood; the answered queries' latencies (each reply checked to be its query's) and the unanswered count."""
    for t in threads:
        t.start()
    latencies, unanswered = [], 0
    try:
        end = time.monotonic() + seconds
        qid = first_qid
        while time.monotonic() < end:
            t0 = time.perf_counter()
            data = ask(qid)
            if data is None:
                unanswered += 1
            else:
                assert codec.decode_expert_reply(data, query_id=qid).query_id == qid
                latencies.append(time.perf_counter() - t0)
            qid += 1
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=5)
    return np.array(latencies), unanswered


def test_expert_answers_its_actor_within_the_deadline_during_a_flood_from_another_identity(
    tmp_path, default_gate
) -> None:
    mport = free_port()
    with processes() as procs, sessions() as opened:
        secrets, ep = secure_router(tmp_path, procs, ["actor0", "actor1"])
        procs.append(
            Proc(
                "expert0",
                ["expert", "serve", "--actor", "actor0", "--metrics-port", str(mport), "--run", RUN,
                 "--connect", ep, *secrets.login("expert0")],
                tmp_path,
            )
        )  # fmt: skip
        actor = login(ep, secrets, "actor0")
        opened.append(actor)
        flooders = [login(ep, secrets, u) for u in ("actor1", "evaluator", "watcher")]
        opened += flooders

        def ask(session, qid: int, who: str = "actor0") -> bytes | None:
            req = codec.ExpertQuery(who, qid, 0, qid, np.array([1.0, 0.0, 1.5]), np.zeros(3), np.zeros(3))
            return wire.query(
                session, keys.expert(RUN, "actor0"), timeout_s=1.0, payload=codec.encode_expert_query(req)
            )

        warmup = [0]

        def first() -> bytes | None:
            warmup[0] += 1
            return ask(actor, 0)

        wait_for(first, 120, "the expert's first answer", procs)
        stop = threading.Event()
        sent = [0]

        def flood(session) -> None:
            i = 0
            while not stop.is_set():
                i += 1
                req = codec.encode_expert_query(
                    codec.ExpertQuery("actor0", 10**9 + i, 0, i, np.zeros(3), np.zeros(3), np.zeros(3))
                )
                for key in (keys.expert(RUN, "actor0"), f"iarl/{RUN}/expert/*", "**"):
                    session.get(key, lambda _r: None, payload=req, timeout=0.5)
                    sent[0] += 1
                time.sleep(0.001)  # ~1,000 rounds a second a thread: a flood, without starving this process

        threads = [threading.Thread(target=flood, args=(f,), daemon=True) for f in flooders for _ in range(2)]
        lat, unanswered = _ask_under_flood(lambda qid: ask(actor, qid), threads, stop, first_qid=1)
        print(f"expert under a flood of {sent[0]} queries from 3 other identities: {len(lat)} answers, "
              f"{unanswered} unanswered, p50 {np.median(lat) * 1e3:.1f} ms, p99 {np.quantile(lat, 0.99) * 1e3:.1f} ms, "
              f"max {lat.max() * 1e3:.1f} ms")  # fmt: skip
        assert sent[0] > 1000 and unanswered == 0 and lat.max() < 1.0
        # none of the flood reached the expert: it answered exactly the actor's queries
        answered = metric(mport, "iarl_expert_queries_total", actor="actor0")
        assert len(lat) <= answered <= len(lat) + warmup[0], (answered, len(lat), warmup[0])


def test_a_second_session_on_the_actors_own_login_cannot_starve_its_paired_expert(
    tmp_path, default_gate
) -> None:
    """Issue "hard to break, round three": a session holding the actor's own password floods its expert with
    valid queries. With the pair key `iarl up` gives the actor and its expert, every one of the flood's queries is
    refused in the expert's callback (counted), and the actor's own queries are all answered in their deadline."""
    from iarl.wire.pair_key import load_pair_key, tag

    mport = free_port()
    with processes() as procs, sessions() as opened:
        secrets, ep = secure_router(tmp_path, procs, ["actor0"])
        pair = secrets.pair_key("actor0")
        key = load_pair_key(pair)
        procs.append(
            Proc(
                "expert0",
                ["expert", "serve", "--actor", "actor0", "--metrics-port", str(mport), "--run", RUN,
                 "--connect", ep, *secrets.login("expert0"), "--pair-key", str(pair)],
                tmp_path,
            )
        )  # fmt: skip
        actor = login(ep, secrets, "actor0")
        thief = login(ep, secrets, "actor0")  # the same login: the router cannot tell the two apart
        opened += [actor, thief]

        def ask(qid: int, signed: bool = True) -> bytes | None:
            req = codec.ExpertQuery(
                "actor0", qid, 0, qid, np.array([1.0, 0.0, 1.5]), np.zeros(3), np.zeros(3)
            )
            payload = codec.encode_expert_query(req)
            return wire.query(
                actor, keys.expert(RUN, "actor0"), timeout_s=1.0, payload=payload,
                attachment=tag(key, payload) if signed else None,
            )  # fmt: skip

        warmup = [0]

        def first() -> bytes | None:
            warmup[0] += 1
            return ask(0)

        wait_for(first, 120, "the expert's first answer", procs)
        assert ask(1, signed=False) is None  # the actor's own session, untagged: refused as well
        stop = threading.Event()
        sent = [0]

        def flood() -> None:
            i = 0
            while not stop.is_set():
                i += 1
                payload = codec.encode_expert_query(
                    codec.ExpertQuery("actor0", 10**9 + i, 0, i, np.zeros(3), np.zeros(3), np.zeros(3))
                )
                forged = bytes(32) if i % 2 else None  # a made-up tag, or none
                thief.get(
                    keys.expert(RUN, "actor0"),
                    lambda _r: None,
                    payload=payload,
                    attachment=forged,
                    timeout=0.5,
                )
                sent[0] += 1
                if i % 20 == 0:
                    time.sleep(0.001)

        threads = [threading.Thread(target=flood, daemon=True) for _ in range(3)]
        lat, unanswered = _ask_under_flood(ask, threads, stop, first_qid=2)
        print(f"expert under a flood of {sent[0]} queries from a second session on its actor's login: {len(lat)} "
              f"answers, {unanswered} unanswered, p50 {np.median(lat) * 1e3:.1f} ms, max {lat.max() * 1e3:.1f} ms")  # fmt: skip
        assert sent[0] > 5000 and unanswered == 0 and lat.max() < 1.0
        # the expert answered exactly the actor's tagged queries, and refused the rest by the tag
        answered = metric(mport, "iarl_expert_queries_total", actor="actor0")
        assert len(lat) <= answered <= len(lat) + warmup[0], (answered, len(lat), warmup[0])
        refused = metric(mport, "iarl_rejected_total", kind="expert_query", reason="bad_pair_tag")
        assert refused >= 1 + 0.5 * sent[0], (refused, sent[0])


# --- exactly once across a learner crash ------------------------------------------------------------------------


def test_acked_seqs_are_exactly_the_checkpointed_ones_across_a_learner_sigkill(tmp_path) -> None:
    from iarl.algos import load_checkpoint
    from services.learner.main import ranges_to_seqs

    mport = free_port()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    run_dir = tmp_path / "run"
    learner_argv = [
        "learner", "--algo", "ppo", "--preset", "smoke", "--iteration-frames", "200", "--epochs", "1",
        "--total-frames", "100000", "--threads", "1", "--max-lag", "100", "--run-dir", str(run_dir),
        "--metrics-port", str(mport), "--run", RUN, "--connect", ep,
    ]  # fmt: skip
    ckpt = run_dir / "checkpoints" / "latest.pt"

    def consumed() -> set[int]:
        return ranges_to_seqs(load_checkpoint(ckpt)["extra"].get("consumed", {})).get("a0", set())

    with processes() as procs, sessions() as opened:
        procs.append(Proc("router", ["router", "--listen", ep], tmp_path))
        wait_port(port, 20, procs[-1])
        s = wire.open_session("client", [ep], connect_timeout_s=3.0)
        opened.append(s)
        acked: set[int] = set()  # every seq ever acked
        recent: set[int] = set()  # acked since the restart
        lock = threading.Lock()

        def on_ack(sample) -> None:
            a = codec.decode_ack(sample.payload.to_bytes())
            with lock:
                acked.update(a.seqs())
                recent.update(a.seqs())

        s.declare_subscriber(keys.ack(RUN, "a0"), on_ack)
        pub = wire.declare_publisher(s, keys.traj(RUN, "a0"))

        def send(seqs) -> None:
            for q in seqs:
                pub.put(codec.encode_chunk(chunk("a0", q, seed=q)))

        learner = Proc("learner", learner_argv, tmp_path)
        procs.append(learner)
        wait_for(lambda: try_scrape(mport), 120, "the learner's metrics", procs)
        time.sleep(1.0)  # its subscriber declared
        send(range(8))  # 200 frames: one iteration
        wait_for(lambda: len(acked) >= 8, 120, "acks of the first iteration", procs)
        send([8, 9])  # 50 frames: ingested, not yet trained or checkpointed
        wait_for(
            lambda: metric(mport, "iarl_learner_chunks_accepted_total", actor="a0") >= 10,
            60,
            "chunks 8 and 9 ingested",
            procs,
        )
        time.sleep(ACK_GRACE_S)
        learner.kill()  # SIGKILL: no chance to save or ack anything more
        with lock:
            before = set(acked)
        assert before == consumed() == set(range(8)), (sorted(before), sorted(consumed()))

        # restarted, it resumes the consumed set: what the actor resends is taken once, duplicates re-acked
        learner = Proc("learner-2", learner_argv, tmp_path)
        procs.append(learner)
        wait_for(lambda: try_scrape(mport), 120, "the restarted learner's metrics", procs)
        time.sleep(1.0)
        with lock:
            recent.clear()
        send([0, 1, 2, 3])  # already checkpointed: acked again at once, not trained again
        wait_for(lambda: {0, 1, 2, 3} <= recent, 30, "re-acks of checkpointed duplicates", procs)
        assert metric(mport, "iarl_learner_chunks_duplicate_total") >= 4
        send(range(8, 16))  # the unacked 8, 9 resent, with 6 new: one iteration
        wait_for(lambda: set(range(8, 16)) <= acked, 120, "acks of the second iteration", procs)
        time.sleep(ACK_GRACE_S)
        with lock:
            assert acked == consumed() == set(range(16)), (sorted(acked), sorted(consumed()))
        extra = load_checkpoint(ckpt)["extra"]
        assert extra["frames_total"] == 16 * 25  # every chunk trained exactly once


ACK_GRACE_S = 1.0  # longer than the learner's re-ack period: any ack that would come has come
