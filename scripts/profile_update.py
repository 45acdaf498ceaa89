"""Where the quick preset's IARL update spends its time, by torch operator (docs/benchmarks.md).

    python scripts/profile_update.py [THREADS]

One iteration of synthetic chunks (2,000 frames, `iarl.algos.batch.synthetic_chunks`), 2 epochs of the quick
preset's minibatches under torch.profiler after a one-epoch warm-up; prints the samples/s and the operators
sorted by their own CPU time. Run it alone: a process beside it changes the figures (docs/benchmarks.md, the
update beside one more process).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile

from iarl.algos.batch import Batch, synthetic_chunks
from iarl.algos.iarl import IARL
from iarl.config import SEQ_LEN, ModelConfig, preset


def main() -> None:
    torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
    cfg = dataclasses.replace(preset("quick").algo, epochs=2)
    model_cfg = ModelConfig()
    chunks = synthetic_chunks(
        2000 // SEQ_LEN, cfg, model_cfg.lstm_hidden, episode_len=400, actors=2, g_frac=0.05
    )
    batch = Batch.from_chunks(chunks, cfg)
    IARL(model_cfg, dataclasses.replace(cfg, epochs=1), seed=0).update(batch)  # oneDNN picks its kernels
    algo = IARL(model_cfg, cfg, seed=0)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        stats = algo.update(batch)
    print(f"samples/s {stats['samples_per_s']:.0f} ({time.perf_counter() - t0:.1f} s under the profiler)")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


if __name__ == "__main__":
    main()
