"""Small Prometheus helpers shared by the services.

Metric objects are created once per process and name (`counter`, `gauge`, `histogram` return the existing one
on a second call), so two services embedded in one process, or a test that builds a service twice, do not
trip prometheus_client's "Duplicated timeseries" error.
"""

from __future__ import annotations

import errno
import logging
import threading
from collections.abc import Sequence
from typing import Any

import prometheus_client
from prometheus_client import Counter, Gauge, Histogram

log = logging.getLogger(__name__)

_lock = threading.Lock()
_metrics: dict[str, tuple[Any, type, tuple[str, ...]]] = {}
_server: tuple[Any, Any, int] | None = None


class MetricsPortInUse(RuntimeError):
    """The metrics port is taken; `str(e)` is the one line to show the user."""


def start_metrics_server(port: int, addr: str = "0.0.0.0") -> int | None:
    """Serve /metrics on `port` (0 = metrics off: returns None). Returns the port.

    `addr` defaults to every interface, as prometheus_client does, so a scraper in another container can reach
    it; metrics carry counters, never secrets. Raises MetricsPortInUse with one clear line if the port is taken,
    ValueError for a port outside 0..65535. A second call in the same process returns the running server's port.
    """
    global _server
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"invalid metrics port {port!r}: use 1..65535, or 0 to turn metrics off")
    if port == 0:
        return None
    with _lock:
        if _server is not None:
            return _server[2]
        try:
            server, thread = prometheus_client.start_http_server(port, addr=addr)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise MetricsPortInUse(
                    f"metrics port {port} is in use: pass --metrics-port with another port, or 0 to turn metrics off"
                ) from None
            raise MetricsPortInUse(f"cannot serve metrics on {addr}:{port}: {e.strerror}") from None
        _server = (server, thread, port)
        return port


def stop_metrics_server() -> None:
    """Stop the server of `start_metrics_server` (tests, clean shutdown)."""
    global _server
    with _lock:
        if _server is not None:
            server, thread, _ = _server
            server.shutdown()
            server.server_close()
            thread.join(timeout=2.0)
            _server = None


def _get_or_create(cls: type, name: str, doc: str, labels: Sequence[str], **kw: Any) -> Any:
    with _lock:
        entry = _metrics.get(name)
        if entry is None:
            entry = (cls(name, doc, list(labels), **kw), cls, tuple(labels))
            _metrics[name] = entry
        elif entry[1:] != (cls, tuple(labels)):
            raise ValueError(f"metric {name} already exists with another type or labels")
        return entry[0]


def counter(name: str, doc: str, labels: Sequence[str] = ()) -> Counter:
    return _get_or_create(Counter, name, doc, labels)


def gauge(name: str, doc: str, labels: Sequence[str] = ()) -> Gauge:
    return _get_or_create(Gauge, name, doc, labels)


def histogram(
    name: str, doc: str, labels: Sequence[str] = (), buckets: Sequence[float] | None = None
) -> Histogram:
    kw = {} if buckets is None else {"buckets": tuple(buckets)}
    return _get_or_create(Histogram, name, doc, labels, **kw)


class Rejections:
    """Count rejected messages by reason and log each reason the first time it is seen.

    One instance per message kind, e.g. `Rejections("traj")` -> counter `iarl_rejected_total{kind="traj",
    reason="bad_shape"}`. The receiver keeps going: a bad message costs a counter increment, never a crash, and
    a flood of them costs one log line per reason. Thread-safe; cheap enough for a zenoh callback.
    """

    METRIC = "iarl_rejected_total"

    def __init__(self, kind: str, logger: logging.Logger | None = None) -> None:
        self.kind = kind
        self.log = logger or log
        self._counter = counter(
            self.METRIC, "Messages rejected on receipt, by message kind and reason", ("kind", "reason")
        )
        self._seen: set[str] = set()
        self._lock = threading.Lock()
        self.counts: dict[str, int] = {}

    def reject(self, reason: str, detail: str = "") -> None:
        self._counter.labels(kind=self.kind, reason=reason).inc()
        with self._lock:
            first = reason not in self._seen
            self._seen.add(reason)
            self.counts[reason] = self.counts.get(reason, 0) + 1
        if first:
            self.log.warning(
                "rejected a %s message (%s): %s; further %s rejections are only counted in %s",
                self.kind,
                reason,
                detail,
                reason,
                self.METRIC,
            )

    def count(self, err: Exception) -> None:
        """Count a `WireError` (any other exception counts as reason `bad_value`)."""
        self.reject(getattr(err, "reason", "bad_value"), getattr(err, "detail", str(err)))

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())
