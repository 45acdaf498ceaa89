"""`iarl bench priority`: does the evaluator's lower priority hold against training's processes?

Two busy loops share one core (pinned with `os.sched_setaffinity`), each in its own session as `iarl up`
starts its services. One runs as is; the other is lowered three ways in turn: not at all, by `os.nice(10)`
alone, and by `iarl.process.lower_priority(10)`. The lowered loop's share of the core is the measure: 0.5 means
the lowering did nothing; the kernel's weights for nice 0 and 10 (1024 and 110) make 0.097 the share that a nice
of +10 should give. Under scheduler autogroups plain nice gives 0.5 (docs/architecture.md, "Cores").
"""

from __future__ import annotations

import os
import subprocess
import sys

from iarl.process import autogroup_nice

_BUSY = """
import os, sys, time
os.sched_setaffinity(0, {int(sys.argv[2])})
from iarl.process import lower_priority
if sys.argv[1] == "nice":
    os.nice(10)
elif sys.argv[1] == "lower_priority":
    lower_priority(10)
end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < end:
    pass
print(os.times().user + os.times().system)
"""

EXPECTED_SHARE = 110 / (1024 + 110)  # sched_prio_to_weight[20] and [30]


def _share(mode: str, seconds: float, core: int) -> float:
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _BUSY, m, str(core), str(seconds)],
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        for m in ("as_is", mode)
    ]
    cpu = [float(p.communicate(timeout=seconds + 60)[0]) for p in procs]
    return cpu[1] / sum(cpu)


def run(seconds: float) -> dict[str, object]:
    """The lowered loop's share of one core for each way of lowering it."""
    core = sorted(os.sched_getaffinity(0))[-1]
    shares = {mode: _share(mode, seconds, core) for mode in ("not_lowered", "nice", "lower_priority")}
    return {
        "autogroups": autogroup_nice() is not None,
        "seconds": seconds,
        "share_of_lowered_loop": shares,
        "expected_share_at_nice_10": EXPECTED_SHARE,
        "ratio_to_expected": shares["lower_priority"] / EXPECTED_SHARE,
    }
