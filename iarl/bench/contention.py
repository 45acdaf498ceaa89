"""`iarl bench contention`: the learner's update next to one busy process, against the same update alone.

Why it matters (docs/benchmarks.md, "A slower machine, and the evaluator beside the update"): torch's CPU kernels run in
OpenMP parallel regions, and libgomp's waiting threads spin before they sleep. When one more runnable process
shares the cores (an evaluator at an equal share, as `iarl study` runs it), a thread that holds a region's
work can be descheduled while its partner spins at the barrier, and the update slows far more than the core it
lost. The evaluator therefore pauses while the learner updates (iarl.flow.UpdateYield).

Each condition runs the quick preset's update (one iteration of synthetic chunks, its epochs and minibatches,
`iarl.bench.cluster.update_rates`) in a child process of its own session, as `iarl up` starts the learner; the
competitor is a busy loop in another session, as the evaluator is. Conditions take turns, round by round. On
2 cores an update that takes about 20 s alone took over 5 minutes beside the busy loop (2026-12-17), so a full
run of 3 rounds can take half an hour; `--rounds 1` or `--frames 400` is the short form.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

from iarl.process import child_env

_UPDATE = """
import json, sys
from iarl.bench.cluster import update_rates
r = update_rates(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), rounds=1)
print(json.dumps(r["samples_per_s"]))
"""

_BUSY = "while True: pass"

# (name, learner threads, a busy process beside it, extra environment)
CONDITIONS = (
    ("alone_2_threads", 2, False, {}),
    ("beside_busy_2_threads", 2, True, {}),
    ("beside_busy_2_threads_passive_wait", 2, True, {"OMP_WAIT_POLICY": "PASSIVE"}),
    ("beside_busy_1_thread", 1, True, {}),
)


def _one(preset_name: str, threads: int, busy: bool, extra: dict, frames: int) -> float:
    competitor = subprocess.Popen([sys.executable, "-c", _BUSY], start_new_session=True) if busy else None
    try:
        out = subprocess.run(
            [sys.executable, "-c", _UPDATE, preset_name, str(threads), str(frames)],
            capture_output=True,
            text=True,
            timeout=900,
            check=True,
            start_new_session=True,
            env=child_env(extra),
        ).stdout
    finally:
        if competitor is not None:
            competitor.kill()
            competitor.wait()
    return float(json.loads(out.strip().splitlines()[-1])[0])


def run(rounds: int = 3, preset_name: str = "quick", frames: int | None = None) -> dict[str, object]:
    """Samples/s of each condition, per round and the median, and each median against the update alone.
    `frames`: per update (default: the preset's iteration); a smaller update keeps the slow conditions short."""
    from iarl.config import preset

    frames = frames or preset(preset_name).algo.iteration_frames
    rates: dict[str, list[float]] = {name: [] for name, *_ in CONDITIONS}
    for r in range(rounds):
        for name, threads, busy, extra in CONDITIONS:
            t0 = time.monotonic()
            rates[name].append(_one(preset_name, threads, busy, extra, frames))
            # one line per update: beside a busy process one can take minutes where it takes 20 s alone
            print(
                f"bench contention: round {r + 1}/{rounds} {name}: {rates[name][-1]:.0f} samples/s "
                f"({time.monotonic() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
    medians = {k: statistics.median(v) for k, v in rates.items()}
    alone = medians["alone_2_threads"]
    return {
        "preset": preset_name,
        "cores": os.cpu_count(),
        "rounds": rounds,
        "frames": frames,
        "samples_per_s": rates,
        "median_samples_per_s": medians,
        "median_against_alone": {k: v / alone for k, v in medians.items()},
        "worst_against_alone": {k: min(v) / alone for k, v in rates.items()},
    }
