"""The dataset of flights (issue 32, iarl/dataset.py): rows as the chunks had them, which chunks `--archive`
keeps, parts written before the checkpoint that lets their acks go, a failed part holding the checkpoint and the
acks back, the `iarl dataset` verbs with one-line errors, and, on a live learner over Zenoh, no acked real-flight
row lost across a SIGKILL."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from iarl import dataset
from iarl.bench.transport import make_chunk
from iarl.config import DEPTH_H, DEPTH_W, SEQ_LEN
from iarl.trajectory import Chunk


def real_chunk(actor: str, seq: int, *, scenario: int = dataset.REAL_SCENARIO, version: int = 0) -> Chunk:
    """A chunk as the MAVSDK actor sends one (scenario REAL_SCENARIO), random contents of its own seed; two
    chunks per episode."""
    return dataclasses.replace(
        make_chunk(seed=seq),
        actor=actor,
        seq=seq,
        episode=seq // 2,
        t0=(seq % 2) * SEQ_LEN,
        version=version,
        scenario=scenario,
    )


def test_rows_read_back_are_the_chunks_steps(tmp_path: Path) -> None:
    chunks = [real_chunk("d0", 0), real_chunk("d0", 1), real_chunk("d1", 0)]
    archive = dataset.Archive(tmp_path / "ds", "real")
    archive.add(chunks)
    path = archive.flush(version=3)
    assert path is not None and path.exists() and not list((tmp_path / "ds").glob(".*tmp"))
    table = dataset.read_table([tmp_path / "ds"])
    assert table.num_rows == 3 * SEQ_LEN
    rows = table.to_pydict()
    for i, c in enumerate(chunks):
        sl = slice(i * SEQ_LEN, (i + 1) * SEQ_LEN)
        assert set(rows["actor"][sl]) == {c.actor} and set(rows["seq"][sl]) == {c.seq}
        assert rows["t"][sl] == list(range(c.t0, c.t0 + SEQ_LEN))
        depth = np.asarray(rows["depth"][sl], np.float32).reshape(SEQ_LEN, DEPTH_H, DEPTH_W)
        np.testing.assert_array_equal(depth, c.depth)
        np.testing.assert_array_equal(np.asarray(rows["features"][sl], np.float32), c.features)
        np.testing.assert_array_equal(np.asarray(rows["action"][sl], np.float32), c.action)
        np.testing.assert_array_equal(np.asarray(rows["a_ref"][sl], np.float32), c.a_ref)
        assert rows["g"][sl] == c.g.tolist() and rows["reward"][sl] == c.reward.tolist()
        assert set(rows["version"][sl]) == {c.version}
    assert archive.pending == []


@pytest.mark.parametrize(
    ("mode", "kept"),
    [
        ("real", {"real", "telemetry"}),
        ("sim", {"sim"}),
        ("all", {"real", "telemetry", "sim"}),
        ("none", set()),
    ],
)
def test_archive_mode_keeps_real_drones_chunks_by_scenario(mode: str, kept: set[str]) -> None:
    by_name = {
        "real": real_chunk("d0", 0),  # the MAVSDK actor's REAL_SCENARIO
        "telemetry": real_chunk("d0", 1, scenario=-1),  # "no known map"
        "sim": real_chunk("a0", 0, scenario=7),  # a simulation scene
    }
    archive = dataset.Archive(Path("unused"), mode)
    archive.add(by_name.values())
    assert {n for n, c in by_name.items() if any(p is c for p in archive.pending)} == kept


def test_dedup_keeps_one_row_per_actor_seq_step(tmp_path: Path) -> None:
    # a crash between the part and the checkpoint: the resent chunk is archived again in a later part
    a = dataset.Archive(tmp_path, "real")
    a.add([real_chunk("d0", 0), real_chunk("d0", 1)])
    a.flush(1)
    a.add([real_chunk("d0", 1), real_chunk("d0", 2)])
    a.flush(1)
    assert dataset.read_table([tmp_path], deduplicate=False).num_rows == 4 * SEQ_LEN
    table = dataset.read_table([tmp_path])
    keys = list(zip(*(table.column(k).to_pylist() for k in dataset.KEY), strict=True))
    assert len(keys) == len(set(keys)) == 3 * SEQ_LEN
    s = dataset.summary(tmp_path)
    assert (s["parts"], s["rows"], s["duplicates"]) == (2, 3 * SEQ_LEN, SEQ_LEN)


def test_summary_counts_take_overs_not_steps(tmp_path: Path) -> None:
    c = real_chunk("d0", 0)
    g = np.zeros(SEQ_LEN, np.uint8)
    g[2:5] = 1  # one take-over of 3 steps
    g[10] = 1  # a second one
    c = dataclasses.replace(c, g=g, action=np.where(g[:, None] == 1, c.a_ref, c.action).astype(np.float32))
    c.sampled = (g == 0).astype(np.uint8)
    a = dataset.Archive(tmp_path, "real")
    a.add([c])
    a.flush(0)
    assert dataset.summary(tmp_path)["actors"]["d0"] == {
        "rows": SEQ_LEN,
        "episodes": 1,
        "interventions": 2,
        "intervened_steps": 4,
    }


# --- the learner: the part before the checkpoint that lets the acks go ----------------------------------------


def make_learner(tmp_path: Path, archive: dataset.Archive):
    from iarl.algos import make_algorithm
    from iarl.config import ModelConfig, preset
    from services.learner.ingest import Ingest
    from services.learner.main import Learner

    cfg = dataclasses.replace(preset("smoke").algo, algo="ppo", epochs=1, max_policy_lag=100)
    algo = make_algorithm("ppo", ModelConfig(), cfg, seed=0)
    ingest = Ingest("t", hidden=ModelConfig().lstm_hidden, state_rows=4, max_lag=100)
    learner = Learner(
        algo,
        cfg,
        name="ppo",
        run="t",
        intervention_penalty=0.0,
        ingest=ingest,
        metrics=mock.MagicMock(),  # Prometheus is not what this tests
        ckpt_path=tmp_path / "checkpoints" / "latest.pt",
        versions_path=tmp_path / "versions.jsonl",
        encode=lambda v: b"w%d" % v,
        archive=archive,
    )
    (tmp_path / "checkpoints").mkdir()
    return learner, ingest


def test_train_iteration_writes_the_part_before_the_checkpoint_and_acks_after(tmp_path: Path) -> None:
    import iarl.algos

    archive = dataset.Archive(tmp_path / "dataset", "real")
    learner, ingest = make_learner(tmp_path, archive)
    chunks = [real_chunk("d0", s) for s in range(3)] + [real_chunk("a0", 0, scenario=4)]
    events: list[str] = []
    real_save = iarl.algos.save_checkpoint

    def save(*args, **kw):
        # at the checkpoint the part holding every real chunk is on disk already
        on_disk = dataset.read_table([tmp_path / "dataset"])
        events.append(f"checkpoint with {sorted(set(on_disk.column('seq').to_pylist()))}")
        return real_save(*args, **kw)

    with mock.patch.object(iarl.algos, "save_checkpoint", save):
        learner.train_iteration(
            chunks, sum(map(len, chunks)), send_acks=lambda: events.append("acks"), broadcast=lambda _w: None
        )
    assert events == ["checkpoint with [0, 1, 2]", "acks"]
    # due after the checkpoint: every chunk trained, the sim one too (archiving decides nothing of acks)
    assert {a: sorted(v) for a, v in ingest.take_acks().items()} == {"d0": [0, 1, 2], "a0": [0]}
    table = dataset.read_table([tmp_path / "dataset"])
    assert set(table.column("actor").to_pylist()) == {"d0"}  # the sim chunk is not archived by default


def test_a_failed_part_holds_back_the_checkpoint_and_the_acks_then_is_retried(tmp_path: Path) -> None:
    archive = dataset.Archive(tmp_path / "dataset", "real")
    learner, ingest = make_learner(tmp_path, archive)
    sent: list[dict] = []

    def send_acks() -> None:
        sent.append(ingest.take_acks())

    with mock.patch.object(dataset, "write_atomic", side_effect=dataset.DatasetError("disk full")):
        learner.train_iteration(
            [real_chunk("d0", 0)], SEQ_LEN, send_acks=send_acks, broadcast=lambda _w: None
        )
    assert sent == [] and not (tmp_path / "checkpoints" / "latest.pt").exists()
    assert [c.seq for c in archive.pending] == [0]  # kept for the next part
    learner.train_iteration([real_chunk("d0", 1)], SEQ_LEN, send_acks=send_acks, broadcast=lambda _w: None)
    assert [sorted(a.get("d0", [])) for a in sent] == [[0, 1]]
    assert sorted(set(dataset.read_table([tmp_path / "dataset"]).column("seq").to_pylist())) == [0, 1]


# --- the verbs ---------------------------------------------------------------------------------------------------


def iarl_cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "iarl.cli", "dataset", *argv], capture_output=True, text=True, timeout=120
    )


def test_ls_export_merge_and_one_line_errors(tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    for name, actor in (("a", "d0"), ("b", "d1")):
        arch = dataset.Archive(tmp_path / name, "real")
        arch.add([real_chunk(actor, 0), real_chunk(actor, 1)])
        arch.flush(0)
    arch = dataset.Archive(tmp_path / "b", "real")
    arch.add([real_chunk("d0", 1)])  # a row both datasets hold
    arch.flush(1)

    r = iarl_cli("ls", str(tmp_path / "a"), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["parts"] == 1 and s["rows"] == 2 * SEQ_LEN and s["actors"]["d0"]["episodes"] == 1
    assert "d0:" in iarl_cli("ls", str(tmp_path / "a")).stdout

    r = iarl_cli("export", str(tmp_path / "a"), "--out", str(tmp_path / "a.parquet"))
    assert r.returncode == 0, r.stderr
    assert pq.read_table(tmp_path / "a.parquet").num_rows == 2 * SEQ_LEN

    r = iarl_cli("merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    merged = dataset.read_table([tmp_path / "m"], deduplicate=False)
    assert merged.num_rows == 4 * SEQ_LEN  # d0's seq 1 once
    assert dataset.summary(tmp_path / "m")["duplicates"] == 0

    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "part-v000000-1.parquet").write_bytes(b"not parquet")
    for argv in (
        ("ls", str(tmp_path / "missing")),
        ("export", str(tmp_path / "missing"), "--out", str(tmp_path / "x.parquet")),
        ("export", str(tmp_path / "a"), "--out", str(tmp_path / "m")),  # a folder
        ("merge", str(tmp_path / "a"), str(tmp_path / "missing"), "--out", str(tmp_path / "m2")),
        ("ls", str(tmp_path / "bad")),
    ):
        r = iarl_cli(*argv)
        assert r.returncode == 2, (argv, r.stdout, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "error" in r.stderr, (argv, r.stderr)
    assert not (tmp_path / "m2").exists()  # nothing written for a bad merge


# --- a live learner over Zenoh: SIGKILL and restart --------------------------------------------------------------

ACK_GRACE_S = 1.0  # longer than the learner's re-ack period: any ack that would come has come


@pytest.mark.slow
def test_no_acked_real_flight_row_is_lost_across_a_learner_sigkill(tmp_path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    from cluster_util import Proc, free_port, sample_value, try_scrape, wait_for, wait_port

    from iarl.wire import codec, keys
    from iarl.wire import session as wire

    run = "ds"
    mport, port = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    run_dir = tmp_path / "run"
    learner_argv = [
        "learner", "--algo", "ppo", "--preset", "smoke", "--iteration-frames", "200", "--epochs", "1",
        "--total-frames", "100000", "--threads", "1", "--max-lag", "100", "--run-dir", str(run_dir),
        "--metrics-port", str(mport), "--run", run, "--connect", ep,
    ]  # fmt: skip
    ds = run_dir / "dataset"

    def accepted() -> float:
        return sample_value(try_scrape(mport) or {}, "iarl_learner_chunks_accepted_total", actor="d0") or 0.0

    def archived_seqs() -> set[int]:
        return set(dataset.read_table([ds]).column("seq").to_pylist()) if ds.is_dir() else set()

    procs: list[Proc] = []
    s = None
    try:
        procs.append(Proc("router", ["router", "--listen", ep], tmp_path))
        wait_port(port, 20, procs[-1])
        s = wire.open_session("client", [ep], connect_timeout_s=3.0)
        acked: set[int] = set()
        lock = threading.Lock()

        def on_ack(sample) -> None:
            a = codec.decode_ack(sample.payload.to_bytes())
            with lock:
                acked.update(a.seqs())

        s.declare_subscriber(keys.ack(run, "d0"), on_ack)
        pub = wire.declare_publisher(s, keys.traj(run, "d0"))

        def send(seqs) -> None:
            for q in seqs:
                pub.put(codec.encode_chunk(real_chunk("d0", q)))

        learner = Proc("learner", learner_argv, tmp_path)
        procs.append(learner)
        wait_for(lambda: try_scrape(mport), 120, "the learner's metrics", procs)
        time.sleep(1.0)  # its subscriber declared
        send(range(8))  # 200 frames: one iteration
        wait_for(lambda: len(acked) >= 8, 120, "acks of the first iteration", procs)
        send([8, 9])  # ingested, not yet trained, archived or acked
        wait_for(lambda: accepted() >= 10, 60, "chunks 8 and 9 ingested", procs)
        time.sleep(ACK_GRACE_S)
        learner.kill()  # SIGKILL: no chance to write or ack anything more
        with lock:
            before = set(acked)
        assert before == set(range(8))
        assert before <= archived_seqs(), (sorted(before), sorted(archived_seqs()))

        learner = Proc("learner-2", learner_argv, tmp_path)
        procs.append(learner)
        wait_for(lambda: try_scrape(mport), 120, "the restarted learner's metrics", procs)
        time.sleep(1.0)
        send(range(8, 16))  # what a spooling drone resends (8, 9) and 6 new: one iteration
        wait_for(lambda: set(range(8, 16)) <= acked, 120, "acks of the second iteration", procs)
        time.sleep(ACK_GRACE_S)
    finally:
        for p in reversed(procs):
            p.stop(timeout=10)
        if s is not None:
            s.close()

    with lock:
        final = set(acked)
    assert final == set(range(16))
    table = dataset.read_table([ds])
    rows = list(zip(*(table.column(k).to_pylist() for k in dataset.KEY), strict=True))
    assert len(rows) == len(set(rows))  # no duplicates after dedup
    for q in final:  # every acked chunk's every step, as it was sent
        c = real_chunk("d0", q)
        assert {t for a, sq, t in rows if sq == q} == set(range(c.t0, c.t0 + SEQ_LEN)), q
    assert dataset.summary(ds)["actors"]["d0"]["rows"] == 16 * SEQ_LEN
