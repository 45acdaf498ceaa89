"""Integration: the real services as processes over real Zenoh on 127.0.0.1.

One small cluster (router, learner, two actors with their experts, evaluator) serves the tests in order:
metrics, hostile input, a late joiner, an actor killed mid-episode, a learner killed and restarted.
"""

from __future__ import annotations

import json
import os
import time

import msgpack
import numpy as np
import pytest
import zenoh
from cluster_util import Proc, free_port, sample_value, scrape, try_scrape, wait_for, wait_port

pytestmark = pytest.mark.slow

ITERATION = 150  # frames per learner iteration: small, so versions advance every few seconds


@pytest.fixture(scope="module")
def gate_path(tmp_path_factory):
    from iarl.expert import gate_fit as gate

    path = tmp_path_factory.mktemp("gate") / "gate.json"
    gate.fit(gate.collect(2500), path, rounds=60)
    return path


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, gate_path):
    root = tmp_path_factory.mktemp("cluster")
    logs = root / "logs"
    logs.mkdir()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    run = "itest"
    common = ["--run", run, "--connect", endpoint]
    ports = {name: free_port() for name in ("learner", "actor0", "actor1", "expert0", "expert1", "evaluator")}
    learner_argv = [
        "learner", "--algo", "iarl", "--preset", "smoke", "--iteration-frames", str(ITERATION), "--epochs", "1",
        "--total-frames", "10000000", "--run-dir", str(root), "--threads", "1", "--metrics-port", str(ports["learner"]), *common,
    ]  # fmt: skip
    procs: dict[str, Proc] = {}
    try:
        procs["router"] = Proc("router", ["router", "--listen", endpoint], logs)
        wait_port(port, 20, procs["router"])
        procs["learner"] = Proc("learner", learner_argv, logs)
        for i in range(2):
            procs[f"expert{i}"] = Proc(
                f"expert{i}",
                [
                    "expert",
                    "serve",
                    "--actor",
                    f"actor{i}",
                    "--gate",
                    str(gate_path),
                    "--metrics-port",
                    str(ports[f"expert{i}"]),
                    *common,
                ],
                logs,
            )
            procs[f"actor{i}"] = Proc(
                f"actor{i}",
                [
                    "actor",
                    "--actor",
                    f"actor{i}",
                    "--seed",
                    str(i),
                    "--metrics-port",
                    str(ports[f"actor{i}"]),
                    *common,
                ],
                logs,
            )
        procs["evaluator"] = Proc(
            "evaluator",
            [
                "evaluator",
                "--gate",
                str(gate_path),
                "--scenes",
                "1",
                "--out",
                str(root / "eval.jsonl"),
                "--metrics-port",
                str(ports["evaluator"]),
                *common,
            ],
            logs,
        )
        yield {
            "root": root,
            "endpoint": endpoint,
            "run": run,
            "ports": ports,
            "procs": procs,
            "learner_argv": learner_argv,
            "logs": logs,
        }
    finally:
        for p in procs.values():
            p.stop()


def learner_version(cluster) -> float | None:
    m = try_scrape(cluster["ports"]["learner"])
    return None if m is None else sample_value(m, "iarl_learner_version")


def wait_version(cluster, at_least: float, timeout: float = 180.0) -> float:
    procs = list(cluster["procs"].values())
    return wait_for(
        lambda: (v := learner_version(cluster)) is not None and v >= at_least and v,
        timeout,
        f"learner version >= {at_least}",
        procs,
    )


@pytest.fixture
def client(cluster):
    from iarl.wire.session import open_session

    s = open_session("client", [cluster["endpoint"]], connect_timeout_s=5.0)
    yield s
    s.close()


def test_cluster_trains_and_every_service_exports_its_metrics(cluster):
    wait_version(cluster, 2)
    expected = {
        "learner": ["iarl_learner_iteration", "iarl_learner_frames", "iarl_learner_samples_trained", "iarl_learner_policy_loss", "iarl_learner_value_loss",
                    "iarl_learner_imitation_loss", "iarl_learner_kl", "iarl_learner_beta", "iarl_learner_sigma", "iarl_learner_queue_depth",
                    "iarl_learner_policy_lag", "iarl_learner_queue_dropped"],
        "actor0": ["iarl_actor_frames", "iarl_actor_episodes", "iarl_actor_intervened_frames", "iarl_actor_collisions", "iarl_actor_weights_version"],
        "expert0": ["iarl_expert_queries", "iarl_expert_latency_seconds"],
        "evaluator": ["iarl_eval_r_nt", "iarl_eval_r_iat", "iarl_eval_intervention_ratio", "iarl_eval_collision_ratio", "iarl_eval_version"],
    }  # fmt: skip
    for service, names in expected.items():
        families = scrape(cluster["ports"][service])  # parsed by prometheus_client's text parser
        missing = [n for n in names if n not in families]
        assert not missing, f"{service} lacks {missing}"
    learner = scrape(cluster["ports"]["learner"])
    assert sample_value(learner, "iarl_learner_frames") >= 2 * ITERATION
    assert sample_value(scrape(cluster["ports"]["expert0"]), "iarl_expert_queries", actor="actor0") > 0


def test_learner_records_every_training_episode_the_actors_report(cluster):
    """episodes.jsonl: one line per ended episode of either actor, kept or dropped, with consistent fields."""
    outcomes = ("collision", "success", "other")

    def recorded():
        m = try_scrape(cluster["ports"]["learner"])
        n = (
            sum(sample_value(m, "iarl_learner_training_episodes", outcome=o) or 0 for o in outcomes)
            if m
            else 0
        )
        return n if n >= 4 else None

    counted = wait_for(
        recorded, 180, "the learner to record four training episodes", list(cluster["procs"].values())
    )
    # the learner writes a line before it counts it; an actor counts a collision before it reports it
    from iarl.report import read_jsonl  # skips a line the learner is still writing

    rows = read_jsonl(cluster["root"] / "episodes.jsonl")
    collided_actor = sum(
        sample_value(scrape(cluster["ports"][a]), "iarl_actor_collisions", actor=a) or 0
        for a in ("actor0", "actor1")
    )
    assert len(rows) >= counted
    assert {r["actor"] for r in rows} <= {"actor0", "actor1"}
    assert all(0 <= r["interventions"] <= r["steps"] and r["steps"] >= 1 for r in rows), rows[:3]
    assert [r["frames"] for r in rows] == sorted(r["frames"] for r in rows)  # frames collected, as they came
    assert sum(r["collision"] for r in rows) <= collided_actor
    # IARL drops a collided episode from training, not from this record
    assert all(r["kept"] == (not r["collision"]) for r in rows)
    assert len({(r["actor"], r["episode"]) for r in rows}) == len(rows)


def test_evaluator_gauges_match_its_json_lines(cluster):
    path = cluster["root"] / "eval.jsonl"
    procs = list(cluster["procs"].values())
    wait_for(lambda: path.is_file() and path.read_text().strip(), 240, "a first evaluation", procs)

    def consistent():
        rows = [json.loads(line) for line in path.read_text().splitlines()]
        m = scrape(cluster["ports"]["evaluator"])
        last = rows[-1]
        if sample_value(m, "iarl_eval_version") != last["version"]:
            return None  # a newer evaluation is being written; look again
        return last, m

    last, m = wait_for(consistent, 30, "evaluator gauges to settle", procs)
    assert sample_value(m, "iarl_eval_r_nt") == pytest.approx(last["r_nt"])
    assert sample_value(m, "iarl_eval_r_iat") == pytest.approx(last["r_iat"])
    assert sample_value(m, "iarl_eval_intervention_ratio") == pytest.approx(last["ir"])
    assert sample_value(m, "iarl_eval_collision_ratio") == pytest.approx(last["collision_rate_nt"])
    assert 0.0 <= last["ir"] <= 1.0 and last["n_scenes"] == 1


def _chunk_bytes(actor: str) -> bytes:
    from iarl.algos.batch import synthetic_chunks
    from iarl.config import AlgoConfig
    from iarl.wire import codec

    chunk = synthetic_chunks(1, AlgoConfig(seq_mode="chunk"))[0]
    chunk.actor = actor
    return codec.encode_chunk(chunk)


# 0xc1 is the one byte msgpack never uses: random bytes were garbage too, but now and then began with an
# array32 or map32 header and were refused as oversized instead (a CI failure), so the reason was luck
NOT_MSGPACK = b"\xc1" * 300


def test_hostile_messages_are_rejected_counted_and_survived(cluster, client):
    from iarl.wire import codec, keys

    run = cluster["run"]
    wait_version(cluster, 1)
    good = msgpack.unpackb(_chunk_bytes("actor0"), raw=False)
    wrong_version = msgpack.packb({**good, "v": 99})
    wrong_schema = msgpack.packb({**good, "schema": "weights"})
    nan_reward = dict(good)
    nan_reward["reward"] = codec.encode_array(
        np.full(len(np.frombuffer(good["reward"]["data"], np.float32)), np.nan, np.float32)
    )
    wrong_shape = dict(good)
    wrong_shape["depth"] = codec.encode_array(np.zeros((3, 7, 7), np.float32))
    oversized = os.urandom(codec.MAX_BYTES["traj"] + 1024)
    traj_key = keys.traj(run, "actor0")
    for payload in (
        NOT_MSGPACK,
        wrong_version,
        wrong_schema,
        msgpack.packb(nan_reward),
        msgpack.packb(wrong_shape),
        oversized,
    ):
        # BLOCK: a put drops by default when the link's queue stays full for 1 ms, and a 4 MiB sample
        # behind five others sometimes was; the test is about what the learner does with what arrives
        client.put(traj_key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    # weights: garbage, the model's names and shapes under a wrong hash, and a consistent message of wrong shapes
    from iarl.policy.model import ActorCritic

    # version 500: ahead of the actor's, within the weights client's bound (+1000), so the tensors are looked
    # at; 10,000 is refused on its version alone (version_jump), before any tensor is decoded
    real = msgpack.unpackb(codec.encode_weights(500, ActorCritic().export_weights()), raw=False)
    for payload in (
        NOT_MSGPACK,
        msgpack.packb({**real, "hash": "0" * 64}),
        codec.encode_weights(500, {"policy.log_std": np.zeros(2, np.float32)}),
        codec.encode_weights(10_000, ActorCritic().export_weights()),
    ):
        client.put(keys.weights(run), payload)
        time.sleep(0.3)  # the actor keeps only the newest broadcast between episodes

    # episode ends: one naming another actor than its key, one with more expert steps than steps, garbage
    episode = codec.EpisodeEnd("actor1", 1, 0, 3, 10, 2, False, False, True, 1.0)
    episode_key = keys.episode(run, "actor0")
    for payload in (
        codec.encode_episode(episode),
        msgpack.packb(
            {
                **msgpack.unpackb(codec.encode_episode(episode), raw=False),
                "actor": "actor0",
                "interventions": 11,
            }
        ),
        NOT_MSGPACK,
    ):
        client.put(episode_key, payload)

    def learner_counts():
        m = try_scrape(cluster["ports"]["learner"])
        if m is None:
            return None
        got = {
            r: sample_value(m, "iarl_rejected", kind="traj", reason=r)
            for r in ("not_msgpack", "bad_version", "bad_schema", "non_finite", "bad_shape", "oversized")
        }
        got["episode bad_value"] = sample_value(m, "iarl_rejected", kind="episode", reason="bad_value")
        got["episode not_msgpack"] = sample_value(m, "iarl_rejected", kind="episode", reason="not_msgpack")
        if got["episode bad_value"] is not None and got["episode bad_value"] < 2:
            return None  # both bad episode messages must be counted
        return got if all(v and v >= 1 for v in got.values()) else None

    procs = list(cluster["procs"].values())
    wait_for(learner_counts, 30, "the learner to count every rejection reason", procs)

    def actor_counts():
        m = try_scrape(cluster["ports"]["actor0"])
        if m is None:
            return None
        got = {
            r: sample_value(m, "iarl_rejected", kind="weights", reason=r)
            for r in ("not_msgpack", "bad_hash", "bad_shape", "version_jump")
        }
        return got if all(v and v >= 1 for v in got.values()) else None

    wait_for(actor_counts, 120, "actor0 to reject the bad weights (it reads them between episodes)", procs)
    for name, p in cluster["procs"].items():
        assert p.alive(), f"{name} died:\n{p.text()[-2000:]}"
    before = learner_version(cluster)
    wait_version(cluster, before + 1)  # and it still trains
    actor = scrape(cluster["ports"]["actor0"])
    assert (
        sample_value(actor, "iarl_actor_weights_version", actor="actor0") < 10_000
    )  # the forged version never loaded


def test_late_joiner_gets_current_weights_within_two_seconds(cluster, client):
    from iarl.wire import codec, keys
    from iarl.wire.session import query

    wait_version(cluster, 1)
    t0 = time.monotonic()
    data = query(client, keys.weights_latest(cluster["run"]), timeout_s=2.0)
    elapsed = time.monotonic() - t0
    assert data is not None and elapsed < 2.0
    w = codec.decode_weights(data)
    assert w.version >= learner_version(cluster) - 1
    # and a real actor started late reports the same fetch in its log
    late = Proc(
        "late-actor",
        [
            "actor",
            "--actor",
            "late",
            "--algo",
            "ppo",
            "--max-episodes",
            "1",
            "--run",
            cluster["run"],
            "--connect",
            cluster["endpoint"],
        ],
        cluster["logs"],
    )
    try:
        line = wait_for(
            lambda: next((ln for ln in late.text().splitlines() if "fetched in" in ln), None),
            60,
            "the late actor's weights",
            [late],
        )
        assert float(line.rsplit("fetched in ", 1)[1].rstrip("s)")) < 2.0
    finally:
        late.stop()


def test_sigkill_of_an_actor_mid_episode_leaves_the_learner_training(cluster):
    procs = cluster["procs"]
    actor1 = procs["actor1"]
    wait_for(
        lambda: (
            (m := try_scrape(cluster["ports"]["actor1"]))
            and sample_value(m, "iarl_actor_frames", actor="actor1")
        ),
        60,
        "actor1 flying",
        [actor1],
    )
    actor1.kill()
    assert not actor1.alive()
    version = learner_version(cluster)
    wait_version(cluster, version + 2)
    assert procs["learner"].alive() and procs["actor0"].alive()


def test_learner_killed_and_restarted_resumes_at_the_next_version_with_its_optimizer(cluster):
    from iarl.algos import load_checkpoint

    procs = cluster["procs"]
    wait_version(cluster, 2)
    procs["learner"].kill()
    ckpt = load_checkpoint(cluster["root"] / "checkpoints" / "latest.pt")  # the file has a sha256 header
    saved_version = ckpt["extra"]["version"]
    adam = ckpt["state"]["optimizers"]
    steps_before = max(float(s["step"]) for opt in adam.values() for s in opt["state"].values())
    assert steps_before > 0
    procs["learner"] = Proc("learner", cluster["learner_argv"], cluster["logs"])
    wait_for(
        lambda: (
            f"version {saved_version}," in procs["learner"].text() and "resumed" in procs["learner"].text()
        ),
        60,
        "the resume line",
        [procs["learner"]],
    )
    wait_version(cluster, saved_version + 1)
    assert learner_version(cluster) == pytest.approx(saved_version + 1, abs=1)
    ckpt2 = load_checkpoint(cluster["root"] / "checkpoints" / "latest.pt")
    assert ckpt2["extra"]["version"] > saved_version
    steps_after = max(
        float(s["step"]) for opt in ckpt2["state"]["optimizers"].values() for s in opt["state"].values()
    )
    assert steps_after > steps_before  # Adam's step count continued rather than restarting
