"""K drones per actor (`iarl actor --envs K`): the batched forward, the batched expert and its wire messages,
the per-drone access rules, and a live cluster whose one actor flies three drones."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cluster_util import run_smoke_up

from iarl.config import DEPTH_H, DEPTH_W, N_FEATURES
from iarl.policy.model import BatchPolicyRunner, PolicyRunner
from iarl.wire import acl, codec, keys

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_a_batched_forward_gives_each_drone_what_its_own_runner_gives() -> None:
    k = 5
    singles = [PolicyRunner() for _ in range(k)]
    weights = singles[0].export_weights()
    for r in singles:
        r.load_weights(weights)
    batch = BatchPolicyRunner(k, weights=weights)
    data = np.random.default_rng(0)
    for t in range(40):
        # some drones park (no grant) on some steps, and drone 2 starts a new episode at step 20
        flying = [i for i in range(k) if (t + i) % 4 != 0]
        if t == 20:
            singles[2].reset()
            batch.reset(2)
        depth = data.random((k, DEPTH_H, DEPTH_W), dtype=np.float32)
        feats = data.random((k, N_FEATURES), dtype=np.float32)
        starts = [singles[i].chunk_start_state() for i in flying]
        assert np.allclose(starts, [batch.chunk_start_state(i) for i in flying], atol=1e-5)
        want = [singles[i].step(depth[i], feats[i], np.random.default_rng([t, i])) for i in flying]
        eps = np.stack([np.random.default_rng([t, i]).standard_normal(2) for i in flying])
        action, logp, mu = batch.step(np.array(flying), depth[flying], feats[flying], eps)
        assert np.allclose(action, [w[0] for w in want], atol=1e-5)
        assert np.allclose(logp, [w[1] for w in want], atol=1e-4)
        assert np.allclose(mu, [w[2] for w in want], atol=1e-5)
    # the mean, for SL and DAgger
    action, _, mu = batch.step(np.arange(k), depth, feats, None, deterministic=True)
    assert np.array_equal(action, mu)


def test_the_batched_expert_decides_as_k_separate_experts(default_gate, scenes) -> None:
    from iarl.expert.expert import Expert, act_batch
    from iarl.expert.gate import GateModel
    from iarl.sim.env import NavigationEnv

    gate = GateModel(default_gate)
    k = 4
    alone = [Expert(gate=gate, seed=[0, i]) for i in range(k)]
    together = [Expert(gate=gate, seed=[0, i], scenes=alone[0].scenes) for i in range(k)]
    envs = [NavigationEnv(scenes=scenes[:90]) for _ in range(k)]
    try:
        for i, env in enumerate(envs):
            env.reset(seed=i, options={"scene": scenes[i * 7]})
        data = np.random.default_rng(1)
        for _ in range(60):
            privs = [env.privileged() for env in envs]
            want = [e.act(p) for e, p in zip(alone, privs, strict=True)]
            got = act_batch(together, privs)
            for w, g in zip(want, got, strict=True):
                assert w.g == g.g and np.allclose(w.a_ref, g.a_ref) and w.p == pytest.approx(g.p, abs=1e-6)
            for env in envs:
                env.step(np.clip(data.normal(0.0, 1.0, 2), -1, 1))
    finally:
        for env in envs:
            env.close()


def _batch_query(slots) -> codec.ExpertBatchQuery:
    k = len(slots)
    z = np.zeros((k, 3))
    return codec.ExpertBatchQuery("actor0", 7, np.array(slots), np.arange(k), np.zeros(k), z, z, z)


def test_batch_queries_and_replies_round_trip_and_bad_ones_are_refused_with_a_reason() -> None:
    q = codec.decode_expert_batch_query(codec.encode_expert_batch_query(_batch_query([0, 3, 5])))
    assert q.slot.tolist() == [0, 3, 5] and q.scenario.tolist() == [0, 1, 2] and q.pos.shape == (3, 3)
    reply = codec.ExpertBatchReply(
        7, q.slot, np.array([0, 1, 0]), np.full((3, 2), 0.5), np.array([0, 1, 0.2])
    )
    r = codec.decode_expert_batch_reply(codec.encode_expert_batch_reply(reply), query_id=7, slot=[0, 3, 5])
    assert r.g.tolist() == [0, 1, 0] and r.a_ref.shape == (3, 2)
    with pytest.raises(codec.WireError) as e:
        codec.decode_expert_batch_reply(codec.encode_expert_batch_reply(reply), query_id=8)
    assert e.value.reason == "stale"
    with pytest.raises(codec.WireError) as e:
        codec.decode_expert_batch_reply(codec.encode_expert_batch_reply(reply), query_id=7, slot=[0, 3, 4])
    assert e.value.reason == "bad_value"
    # a duplicated drone, or more drones than an actor may fly, never reaches the expert
    for slots, reason in (([1, 1], "bad_value"), (list(range(65)), "bad_shape")):
        raw = codec.encode_expert_batch_query(_batch_query(slots))
        with pytest.raises(codec.WireError) as e:
            codec.decode_expert_batch_query(raw)
        assert e.value.reason in (reason, "oversized")
    # a single drone's query is not a batch
    single = codec.encode_expert_query(
        codec.ExpertQuery("actor0", 1, 0, 0, np.zeros(3), np.zeros(3), np.zeros(3))
    )
    with pytest.raises(codec.WireError) as e:
        codec.decode_expert_batch_query(single)
    assert e.value.reason == "bad_schema"


def test_an_actors_login_may_use_its_own_drones_keys_and_no_one_elses() -> None:
    assert keys.drone_names("actor0", 1) == ["actor0"]
    assert keys.drone_names("actor0", 3) == ["actor0-0", "actor0-1", "actor0-2"]
    drones = {"actor0": keys.drone_names("actor0", 3)}
    ids = acl.cluster_identities(["actor0", "actor1"], drones=drones)
    rules = {i.user: acl.role_rules("r", i) for i in ids}

    def allowed(user: str, message: str, key: str) -> bool:
        return any(message in r["messages"] and key in r["key_exprs"] for r in rules[user])

    assert allowed("actor0", "put", "iarl/r/traj/actor0-2")
    assert allowed("actor0", "query", "iarl/r/grant/actor0-1")
    assert allowed("actor0", "query", "iarl/r/expert/actor0")  # one expert service for all its drones
    assert not allowed("actor0", "put", "iarl/r/traj/actor0")  # it flies drones 0..2, not itself
    assert not allowed("actor0", "put", "iarl/r/traj/actor1")
    assert not allowed("actor1", "put", "iarl/r/traj/actor0-0")
    assert allowed("actor1", "put", "iarl/r/traj/actor1")  # a single-drone actor keeps its keys
    with pytest.raises(ValueError):
        acl.Identity("expert0", "expert", "actor0", ("actor0-0",))


@pytest.mark.slow
def test_one_actor_flying_three_drones_trains_the_learner_through_the_access_rules(tmp_path) -> None:
    """`iarl up --envs 3`, secure: three drones' independent episodes and chunk streams reach the learner."""
    run_dir, versions, episodes = run_smoke_up(tmp_path, ["--actors", "1", "--envs", "3"])
    assert max(v["version"] for v in versions) >= 3, versions  # three iterations of 500 frames
    drones = {e["actor"] for e in episodes}
    assert drones <= {"actor0-0", "actor0-1", "actor0-2"} and len(drones) >= 2, drones
    ids = [e["episode"] for e in episodes]
    assert len(ids) == len(set(ids))  # each drone's own episode ids, never shared
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert "rejected" not in learner_log and "denied" not in learner_log.lower(), learner_log[-2000:]
    actor_log = (run_dir / "logs" / "actor0.log").read_text()
    assert "flying 3 drone(s)" in actor_log


def test_iarl_secrets_envs_lets_each_slot_fly_k_drones_or_one(tmp_path) -> None:
    """The compose cluster's logins (`iarl secrets --envs K`): a replica's slot keys its K drones, and the same
    slot taken by a real drone keys its own name."""
    from services import secrets

    args = secrets.build_parser().parse_args(
        ["--run", "r", "--actors", "2", "--envs", "3", "--out", str(tmp_path)]
    )
    assert secrets.main(args) == 0
    rules = json.loads((tmp_path / "acl.json5").read_text())  # written as plain JSON
    puts = {
        tuple(r["key_exprs"])
        for r in rules["rules"]
        if r["id"].startswith("actor1-") and "put" in r["messages"] and r["flows"] == ["ingress"]
    }
    keys_ = {k for ks in puts for k in ks}
    assert {"iarl/r/traj/actor1", "iarl/r/traj/actor1-0", "iarl/r/traj/actor1-2"} <= keys_
    assert not any(k.startswith("iarl/r/traj/actor0") for k in keys_)


def test_every_drone_that_spends_its_grant_reports_it_so_the_epoch_closes_without_a_lease(
    monkeypatch,
) -> None:
    """With 8 drones sharing an epoch, the learner's epoch completes as soon as the drones have flown it: each
    drone reports its spent grant at once, while the drones with nothing new to say ask one at a time."""
    import threading
    from types import SimpleNamespace

    from iarl.flow import GrantLedger
    from iarl.wire import session as wire_session
    from services.actor.credit import CreditClient
    from services.actor.fleet import Drone, Fleet

    clock = [0.0]
    ledger = GrantLedger(slice_frames=100, lease_s=10.0, clock=lambda: clock[0])
    asks: list[str] = []

    def query(_session, key, timeout_s, payload):  # the learner's queryable, without Zenoh
        req = codec.decode_grant_request(payload)
        asks.append(req.actor)
        return codec.encode_grant(ledger.request(req))

    monkeypatch.setattr(wire_session, "query", query)
    counters = {name: SimpleNamespace(inc=lambda *_a: None) for name in ("granted", "grant_timeouts")}
    stop = threading.Event()
    drones = [
        Drone(
            slot=i,
            name=f"a-{i}",
            env=None,
            rng=np.random.default_rng(i),
            credit=CreditClient(None, "r", f"a-{i}", stop, counters),
            recorder=SimpleNamespace(cut=lambda _obs: None, version=0),
            flight=SimpleNamespace(obs=None),
        )
        for i in range(8)
    ]
    fleet = Fleet(
        drones, None, None, [], version=0, use_weights=lambda v: v, publish=lambda *_a: None,
        episode_ended=lambda *_a: None, hold_episodes=True, flies_mean=False, stop=stop, m={},
    )  # fmt: skip
    ledger.open(version=0, frames=1000)  # ten slices for eight drones
    flown = 0
    for _ in range(1000):  # a step of every flying drone each time
        flying = fleet._flying()
        if not flying:
            break
        for d in flying:
            d.credit.spend()
            flown += 1
    assert flown == 1000
    # no lease has run out (the clock never moved), yet the ledger knows every grant is spent
    assert ledger.complete()
    assert ledger.outstanding() == 0
    # the updating learner is asked by one waiting drone per POLL_S, not by all eight
    ledger.close()
    before = len(asks)
    for _ in range(5):
        assert fleet._flying() == []
    assert len(asks) - before <= 1
