"""`iarl bench cluster`: frames/s the real cluster trains, against the bound for that configuration measured in
the same run.

Three measurements, one after the other on the same machine (so each has it to itself):

1. **Update alone.** `IARL.update` in this process, on synthetic chunks of one iteration's size, with the
   learner's threads and the preset's epochs and minibatch: U samples/s, i.e. U / epochs frames/s.
2. **Collection alone.** The real router, N actors and their experts, and a learner that grants frames but
   never updates (an iteration larger than the window): C frames/s arriving at the learner.
3. **The cluster.** The same services with a learner that trains: T frames/s trained, counted between the
   first and the last weights version inside the window (the trained-frames gauge moves in steps).

With flow control (iarl.flow) collection and update run in turn, each with the whole machine, so the bound is
the sequential one: 1 / (1/C + epochs/U). (If they overlapped without slowing each other it would be
min(C, U/epochs); that is reported too, as `overlap_bound`.) ratio = T / sequential bound.

The fraction of collected frames trained on compares what the learner trained with what the actors flew, in
the same window. IARL drops collided episodes by rule (the paper's choice), so that share is reported apart.
No evaluator runs.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

from iarl.process import learner_threads, spawn_iarl, stop_children, wait_listening


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def metric_value(port: int, name: str) -> float | None:
    """A metric's value (the sum over its label sets) from one /metrics page; None if unreachable."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2) as r:
            text = r.read().decode()
    except OSError:
        return None
    total, seen = 0.0, False
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            total += float(line.rsplit(" ", 1)[1])
            seen = True
    return total if seen else None


def update_rates(preset_name: str, threads: int, iteration_frames: int, rounds: int = 2) -> dict:
    """IARL.update's samples/s on one iteration of synthetic chunks, `rounds` times, each from a fresh algorithm
    (so every round computes the same thing), after a one-epoch warm-up (oneDNN picks its kernels on first use).
    """
    import torch

    from iarl.algos.batch import Batch, synthetic_chunks
    from iarl.algos.iarl import IARL
    from iarl.config import SEQ_LEN, ModelConfig, preset

    torch.set_num_threads(threads)
    cfg = preset(preset_name).algo
    model_cfg = ModelConfig()
    chunks = synthetic_chunks(
        iteration_frames // SEQ_LEN, cfg, model_cfg.lstm_hidden, episode_len=400, actors=2, g_frac=0.05
    )
    batch = Batch.from_chunks(chunks, cfg)
    IARL(model_cfg, dataclasses.replace(cfg, epochs=1), seed=0).update(batch)
    rates = [IARL(model_cfg, cfg, seed=0).update(batch)["samples_per_s"] for _ in range(rounds)]
    return {"samples_per_s": rates, "epochs": cfg.epochs, "frames": batch.n_steps}


def _update_alone(preset_name: str, threads: int, iteration_frames: int) -> dict:
    """Isolated update throughput: the best of two rounds of `update_rates`."""
    r = update_rates(preset_name, threads, iteration_frames, rounds=2)
    return {**r, "samples_per_s": max(r["samples_per_s"])}


class _Cluster:
    """Router, learner, N actors with their experts as processes over loopback; metrics on free ports."""

    def __init__(
        self, n_actors: int, learner_args: list[str], log_dir: Path, tag: str, envs: int = 1
    ) -> None:
        self.port = free_port()
        self.learner_mport = free_port()
        self.actor_mports = [free_port() for _ in range(n_actors)]
        endpoint = f"tcp/127.0.0.1:{self.port}"
        run = f"bench-{tag}"
        common = ["--run", run, "--connect", endpoint]
        self.procs: list[subprocess.Popen] = []

        def spawn(name: str, argv: list[str]) -> subprocess.Popen:
            self.procs.append(spawn_iarl(argv, log_dir / f"{run}-{name}.log"))
            return self.procs[-1]

        router = spawn("router", ["router", "--listen", endpoint])
        if not wait_listening(self.port, 20.0, router):
            # the logs live in a temporary folder that is gone once the bench returns: say the tail here
            self.stop()
            log = (log_dir / f"{run}-router.log").read_text(errors="replace")[-2000:]
            raise RuntimeError(f"the router did not start on {endpoint}:\n{log}")
        spawn(
            "learner",
            [
                "learner",
                *learner_args,
                "--run-dir",
                str(log_dir / run),
                "--metrics-port",
                str(self.learner_mport),
            ]
            + common,
        )
        for i, mport in enumerate(self.actor_mports):
            spawn(f"expert{i}", ["expert", "serve", "--actor", f"a{i}", *common])
            spawn(
                f"actor{i}",
                [
                    "actor",
                    "--actor",
                    f"a{i}",
                    "--seed",
                    str(i),
                    "--envs",
                    str(envs),
                    "--metrics-port",
                    str(mport),
                ]
                + common,
            )

    def learner(self, name: str) -> float:
        return metric_value(self.learner_mport, name) or 0.0

    def flown(self) -> float:
        return sum(metric_value(p, "iarl_actor_frames_total") or 0.0 for p in self.actor_mports)

    def dropped_collided(self) -> float:
        return sum(
            metric_value(p, "iarl_actor_frames_dropped_collided_total") or 0.0 for p in self.actor_mports
        )

    def wait_for_frames(self, deadline_s: float = 240.0) -> None:
        end = time.monotonic() + deadline_s
        while time.monotonic() < end and self.learner("iarl_learner_frames_received_total") <= 0:
            time.sleep(0.5)

    def stop(self) -> None:
        stop_children(self.procs[::-1], 15.0)


def _collection_alone(n_actors: int, seconds: float, log_dir: Path, envs: int = 1) -> dict:
    cluster = _Cluster(
        n_actors,
        ["--iteration-frames", str(10**9), "--total-frames", str(10**10)],
        log_dir,
        f"collect{n_actors}x{envs}",
        envs,
    )
    try:
        cluster.wait_for_frames()
        time.sleep(5.0)  # past the first episodes' start-up
        f0, t0 = cluster.learner("iarl_learner_frames_received_total"), time.monotonic()
        time.sleep(seconds)
        f1, t1 = cluster.learner("iarl_learner_frames_received_total"), time.monotonic()
        return {"frames_per_s": (f1 - f0) / (t1 - t0), "window_s": t1 - t0}
    finally:
        cluster.stop()


def _training(
    n_actors: int, seconds: float, preset_name: str, threads: int, log_dir: Path, envs: int = 1
) -> dict:
    cluster = _Cluster(
        n_actors,
        ["--preset", preset_name, "--total-frames", str(10**10), "--threads", str(threads)],
        log_dir,
        f"train{n_actors}x{envs}",
        envs,
    )
    try:
        cluster.wait_for_frames()

        # the window runs from one version change to the last one before its end: trained frames move in steps
        def wait_version_change(after: float, deadline: float) -> tuple[float, float] | None:
            while time.monotonic() < deadline:
                v = cluster.learner("iarl_learner_version")
                if v > after:
                    return v, time.monotonic()
                time.sleep(0.05)
            return None

        first = wait_version_change(cluster.learner("iarl_learner_version"), time.monotonic() + 240)
        if first is None:
            raise RuntimeError("the learner trained no version within 240 s; see its log")
        v0, t0 = first
        frames0 = cluster.learner("iarl_learner_frames")
        upd0 = cluster.learner("iarl_learner_update_seconds_total")
        flown0, dropped0 = cluster.flown(), cluster.dropped_collided()
        last = (v0, t0, frames0, upd0, flown0, dropped0)
        end = t0 + seconds
        while True:
            nxt = wait_version_change(last[0], end)
            if nxt is None:
                break
            last = (
                nxt[0],
                nxt[1],
                cluster.learner("iarl_learner_frames"),
                cluster.learner("iarl_learner_update_seconds_total"),
                cluster.flown(),
                cluster.dropped_collided(),
            )
        v1, t1, frames1, upd1, flown1, dropped1 = last
        if v1 == v0:
            raise BenchError(
                f"only one weights version was trained in the {seconds:.0f} s window, so no rate can be "
                "measured: raise --seconds"
            )
        trained = frames1 - frames0
        flown = flown1 - flown0
        dropped = dropped1 - dropped0
        return {
            "trained_frames_per_s": trained / (t1 - t0),
            "versions": int(v1 - v0),
            "window_s": t1 - t0,
            "frames_trained": trained,
            "frames_flown": flown,
            "frames_dropped_collided": dropped,
            "trained_fraction": trained / max(flown, 1.0),
            "trained_fraction_of_kept": trained / max(flown - dropped, 1.0),
            "learner_update_share": (upd1 - upd0) / (t1 - t0),
            "stale_frames": cluster.learner("iarl_learner_frames_dropped_total"),
            "queue_drops": cluster.learner("iarl_learner_queue_dropped_total"),
        }
    finally:
        cluster.stop()


class BenchError(RuntimeError):
    """A measurement that could not be made (too few versions in the window): one line saying what to raise."""


def _one_setting(
    n_actors: int, envs: int, seconds: float, preset_name: str, threads: int, u: float, tmp: Path
) -> dict:
    collect = _collection_alone(n_actors, min(seconds, 40.0), tmp, envs)
    train = _training(n_actors, seconds, preset_name, threads, tmp, envs)
    c = collect["frames_per_s"]
    sequential = 1.0 / (1.0 / c + 1.0 / u)
    return {
        "envs": envs,
        "collection_alone_frames_per_s": c,
        "collection_frames_per_s_per_core": c / (os.cpu_count() or 1),
        "sequential_bound_frames_per_s": sequential,
        "overlap_bound_frames_per_s": min(c, u),
        "trained_frames_per_s": train["trained_frames_per_s"],
        "ratio_to_bound": train["trained_frames_per_s"] / sequential,
        **{k: v for k, v in train.items() if k != "trained_frames_per_s"},
    }


def run(args) -> dict:
    """Update alone once, then collection alone and the training cluster for each drone count of `--envs`
    (default 1 and 8: one drone per actor, today's layout, beside K in one batched actor), in one run."""
    from iarl.config import preset

    seconds = max(float(getattr(args, "seconds", 120.0)), 30.0)
    n_actors = int(getattr(args, "actors", None) or 2)
    preset_name = getattr(args, "preset", None) or "quick"
    envs = [int(k) for k in (getattr(args, "envs", None) or "1,8").split(",")]
    threads = learner_threads(n_actors)
    cfg = preset(preset_name).algo
    update = _update_alone(preset_name, threads, cfg.iteration_frames)
    u = update["samples_per_s"] / update["epochs"]  # frames/s the update alone trains
    with tempfile.TemporaryDirectory(prefix="iarl-bench-cluster-") as tmp:
        settings = [_one_setting(n_actors, k, seconds, preset_name, threads, u, Path(tmp)) for k in envs]
    base = settings[0]["collection_alone_frames_per_s"]
    for s in settings:
        s["collection_vs_first"] = s["collection_alone_frames_per_s"] / base
    return {
        "preset": preset_name,
        "actors": n_actors,
        "learner_threads": threads,
        "cores": os.cpu_count(),
        "iteration_frames": cfg.iteration_frames,
        "epochs": cfg.epochs,
        "update_alone_samples_per_s": update["samples_per_s"],
        "update_alone_frames_per_s": u,
        "settings": settings,
    }
