"""Live telemetry of one actor's drone (`iarl/<run>/telemetry/<actor>`), read by the pilot console.

A `telemetry` v1 message is a snapshot of one step: where the drone is, the depth image the policy saw, the
policy's action and the expert's, who flew it (g), the weights version and the episode's reward and
intervention count so far. It is validated like every wire message (`iarl.wire.codec`: bounded size, known
fields only, types, shapes, ranges, finiteness).

Telemetry is a view, never data the system needs: the actor puts at most one message every `period_s`
(0.1 s, so at most 10 Hz whatever its step rate), with congestion control DROP and low priority, so a slow
link or a slow console loses frames and never slows the actor (docs/architecture.md, "Wire").

The schema (`Telemetry`, `encode_telemetry`, `decode_telemetry`) lives in `iarl.wire.msg_telemetry` and is
exported by `iarl.wire.codec` with the others; this module is the actor's side of it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from iarl.wire import keys
from iarl.wire.codec import Telemetry, encode_telemetry

log = logging.getLogger(__name__)

PERIOD_S = 0.1  # the actor's bound: at most 10 messages a second


def depth_to_uint8(depth: np.ndarray) -> np.ndarray:
    """The policy's depth (scaled to [0, 1]) as 0..255: a quarter of the message a float32 image would be."""
    return np.round(np.clip(np.asarray(depth, np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)


class TelemetryTap:
    """An actor's side: puts a telemetry message at most every `period_s`.

    `offer(build)` is the one way in: it costs one clock read when the rate bound says no, and calls `build()`
    for the message only when one goes out. `hook(recorder)` is the simulated actor's `on_transition` for
    `iarl.rollout.run_episode`; the real-drone actor calls `offer` from its own step
    (services/actor/mavsdk_episodes.py). It never blocks and never raises into the flight loop: the publisher
    drops under congestion, and a failure to build, encode or put is logged (once a minute at most) and the
    frame skipped.
    """

    def __init__(
        self,
        session: Any,
        run: str,
        actor: str,
        env: Any = None,
        backend: str = "sim",
        period_s: float = PERIOD_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        import zenoh

        from iarl.wire.session import declare_publisher

        self.actor, self.env, self.backend, self.period_s, self.clock = actor, env, backend, period_s, clock
        # block=False: CongestionControl.DROP, the sample is dropped rather than the put waiting
        self.publisher = declare_publisher(
            session, keys.telemetry(run, actor), block=False, priority=zenoh.Priority.DATA_LOW
        )
        self._last = -float("inf")
        self._last_error_log = -float("inf")
        self.sent = self.failed = 0

    def offer(self, build: Callable[[], Telemetry], force: bool = False) -> bool:
        """Put `build()` unless a message went out less than `period_s` ago (`force`: an episode's last step,
        which the page must see). Returns whether one was sent."""
        now = self.clock()
        if now - self._last < self.period_s and not force:
            return False  # the rate bound: the common case costs one clock read
        self._last = now
        try:
            self.publisher.put(encode_telemetry(build()))
        except Exception as e:  # a view must never take the actor down
            self.failed += 1
            if now - self._last_error_log > 60.0:
                self._last_error_log = now
                log.warning("telemetry frame not sent: %s", e)
            return False
        self.sent += 1
        return True

    def hook(self, recorder: Any) -> Callable[[Any], None]:
        """The `on_transition` of one simulated episode: its reward and interventions are summed from zero; the
        episode id, scenario and weights version are read from its chunk recorder when a message goes out."""
        sums = {"reward": 0.0, "interventions": 0}

        def on_transition(s: Any) -> None:
            sums["reward"] += float(s.r)
            sums["interventions"] += int(s.g)
            self.offer(lambda: self._sim_message(s, recorder, sums), force=s.terminated or s.truncated)

        return on_transition

    def _sim_message(self, s: Any, recorder: Any, sums: dict) -> Telemetry:
        st = self.env.privileged().state
        d = s.decision
        return Telemetry(
            actor=self.actor,
            backend=self.backend,
            episode=int(recorder.episode),
            step=int(s.index),
            scenario=int(recorder.scenario),
            version=int(recorder.version),
            t=time.time(),
            pos=np.array([st.x, st.y, st.z]),
            vel=np.array([st.vx, st.vy, st.vz]),
            att=np.array([st.roll, st.pitch, st.yaw]),
            depth=depth_to_uint8(s.obs["depth"]),
            action=np.clip(np.asarray(s.action, np.float32), -1.0, 1.0),
            a_ref=np.clip(np.asarray(d.a_ref if d is not None else (0.0, 0.0), np.float32), -1.0, 1.0),
            g=int(s.g),
            p=float(d.p) if d is not None else 0.0,
            reward=sums["reward"],
            interventions=sums["interventions"],
        )

    def close(self) -> None:
        self.publisher.undeclare()
