"""How fast a run's updates went while an evaluation ran beside them, against the updates that ran alone.

From a run folder's `versions.jsonl` (each update's end `time`, `update_s`, `samples_per_s`) and `eval.jsonl`
(each test's end `time` and `seconds`): an update overlaps a test when their intervals meet. Used in
docs/benchmarks.md to show what the evaluator's yield to updates (iarl.flow.UpdateYield) changed:

    python -m iarl.bench.overlap results/main/sl-s0 --after 2026-12-17T19:19
"""

from __future__ import annotations

import argparse
import json
import statistics
from datetime import datetime, timezone
from pathlib import Path

from iarl.report import read_jsonl


def overlap(run_dir: Path, after: float = 0.0, before: float = float("inf")) -> dict[str, object]:
    """Median samples/s of the updates that overlapped a test and of those that did not, in [after, before)."""
    tests = [
        (e["time"] - e["seconds"], e["time"]) for e in read_jsonl(run_dir / "eval.jsonl") if "seconds" in e
    ]
    beside: list[float] = []
    alone: list[float] = []
    for v in read_jsonl(run_dir / "versions.jsonl"):
        if "update_s" not in v or not after <= v["time"] < before:
            continue
        start, end = v["time"] - v["update_s"], v["time"]
        (beside if any(s < end and start < e for s, e in tests) else alone).append(v["samples_per_s"])

    def med(xs: list[float]) -> float | None:
        return statistics.median(xs) if xs else None

    m_beside, m_alone = med(beside), med(alone)
    return {
        "updates_beside_a_test": len(beside),
        "updates_alone": len(alone),
        "median_samples_per_s_beside_a_test": m_beside,
        "median_samples_per_s_alone": m_alone,
        "beside_over_alone": m_beside / m_alone if m_beside and m_alone else None,
    }


def _when(text: str) -> float:
    t = datetime.fromisoformat(text)
    return (t if t.tzinfo else t.replace(tzinfo=timezone.utc)).timestamp()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m iarl.bench.overlap", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--after", type=_when, default=0.0, help="only updates ending after this UTC time (ISO)")
    p.add_argument("--before", type=_when, default=float("inf"), help="only updates ending before this time")
    args = p.parse_args(argv)
    for name in ("versions.jsonl", "eval.jsonl"):
        if not (args.run_dir / name).is_file():
            p.error(f"{args.run_dir / name} does not exist: give a run folder of `iarl up` or `iarl study`")
    print(json.dumps(overlap(args.run_dir, args.after, args.before), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
