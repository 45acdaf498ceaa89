"""Zenoh sessions with explicit endpoints, deadlines, and callbacks that only hand off to bounded queues.

Behaviour of eclipse-zenoh 1.10 this module relies on (checked by experiment, see tests/test_wire_zenoh.py):

- A client whose router is unreachable (connection refused, unknown host, wrong user/password) fails `zenoh.open`
  with `ZError("Unable to connect to any of [...]. Timeout!")` after `connect/timeout_ms`, retrying every
  `connect/retry/period_*` meanwhile. With the client default `timeout_ms = 0` it fails after one try. A peer
  keeps retrying in the background unless `connect/exit_on_failure` is set, so we set it: every wait has a deadline.
- A listen endpoint whose port is taken fails at once with `ZError("Can not create a new TCP listener bound to
  tcp/...: [...: Address already in use (os error 98) ...]")` when `listen/timeout_ms = 0` (the default). A
  listen timeout would replace that message by "deadline has elapsed", so we leave it at 0.
- A router does not relay between two *peers* that cannot reach each other: peers find each other by gossip and
  connect directly, which needs a listen endpoint on each. Clients always go through their router. The services
  therefore run as clients of one router; peer mode listens on loopback unless told otherwise.
- Multicast scouting is on by default in zenoh: two runs on one host (or one LAN) would find each other. We turn it
  off; every session names its endpoints.
- `put` drops by default (CongestionControl.DROP): when the link's queue stays full for 1 ms the sample is gone,
  silently. A burst of 300 chunks of 156 KB under CPU load lost 242 of them that way, and none with BLOCK. Data
  that must arrive (chunks, weights, acks) goes through `declare_publisher(..., block=True)` / `put(...)` here.
- A plain Python callable given as a handler runs on a zenoh-python thread (`pyo3-closure`) fed by zenoh's
  network threads; if it is slow the samples pile up behind it. Our callbacks only `put_nowait` into a
  `BoundedQueue`, so they never block and memory stays bounded; the work happens on the caller's threads.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import re
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import zenoh

from iarl.wire import keys
from iarl.wire.codec import MAX_BYTES

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
DEFAULT_CONNECT_TIMEOUT_S = 5.0
# zenoh accepts 1 GiB messages by default; our largest schema is 64 MiB of weights, so a peer cannot make a
# session reassemble more than this.
DEFAULT_MAX_MESSAGE_BYTES = max(MAX_BYTES.values()) + 8 * 1024 * 1024
# transport/link/tls keys passed through by `make_config(tls=...)`. Use endpoints `tls/<host>:<port>`.
# A router listening on TLS needs listen_certificate + listen_private_key; its clients need root_ca_certificate
# (the CA that signed the router's certificate) and, with enable_mtls, connect_certificate + connect_private_key.
TLS_KEYS = (
    "root_ca_certificate",
    "listen_certificate",
    "listen_private_key",
    "connect_certificate",
    "connect_private_key",
    "enable_mtls",
    "verify_name_on_connect",
    "close_link_on_expiration",
)
_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/([^?#\s]+)([?#]\S*)?")
_HOSTPORT_RE = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})")


class SessionError(RuntimeError):
    """A session could not be opened. `str(e)` is one line saying what is wrong and what to do.

    kind: "unreachable" | "port_in_use" | "bad_endpoint" | "bad_auth" | "other"
    """

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


# --- configuration -----------------------------------------------------------------------------------------------


def check_endpoint(endpoint: str) -> str:
    """Return `endpoint` if it looks like `<proto>/<host>:<port>`; raise ValueError with an example otherwise."""
    m = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
    ok = m is not None
    if ok and m.group(1) != "unixsock-stream":
        hp = _HOSTPORT_RE.fullmatch(m.group(2))
        ok = hp is not None and int(hp.group(2)) <= 65535
    if not ok:
        raise ValueError(
            f"invalid endpoint {endpoint!r}: endpoints look like tcp/127.0.0.1:7447 (or tls/host:port)"
        )
    return endpoint


def check_usrpwd_file(path: str) -> str:
    """Check a router's user/password dictionary: one `user:password` per line."""
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except OSError as e:
        raise ValueError(f"cannot read the user/password file {path}: {e.strerror}") from None
    entries = [ln for ln in lines if ln.strip()]
    if not entries:
        raise ValueError(f"the user/password file {path} is empty: write one user:password per line")
    for i, ln in enumerate(lines, 1):
        if ln.strip() and (":" not in ln or not ln.split(":", 1)[0] or not ln.split(":", 1)[1]):
            raise ValueError(f"{path} line {i} is not user:password")
    return path


def usrpwd_users(path: str) -> list[str]:
    """The user names of a user/password dictionary."""
    with open(check_usrpwd_file(path), encoding="utf-8") as f:
        return [ln.split(":", 1)[0] for ln in f.read().splitlines() if ln.strip()]


def learner_only_weights_acl(learner_users: Sequence[str], all_users: Sequence[str]) -> dict:
    """A zenoh `access_control` section: only `learner_users` may put weights or serve `weights/latest`.

    Everything else stays allowed. Zenoh matches subjects by authenticated user name, so with a user/password
    dictionary every other user of it is listed; a user outside the dictionary cannot connect at all.
    """
    learners = set(learner_users)
    unknown = sorted(learners - set(all_users))
    if unknown:
        raise ValueError(f"learner user(s) {', '.join(unknown)} are not in the user/password file")
    others = sorted(set(all_users) - learners)
    acl: dict[str, Any] = {
        "enabled": True,
        "default_permission": "allow",
        "rules": [],
        "subjects": [],
        "policies": [],
    }
    if others:
        acl["rules"] = [
            {
                "id": "weights_writers",
                "messages": ["put", "delete", "declare_queryable", "reply"],
                "flows": ["ingress"],
                "permission": "deny",
                "key_exprs": [f"{keys.PREFIX}/*/weights", f"{keys.PREFIX}/*/weights/**"],
            }
        ]
        acl["subjects"] = [{"id": "not_learner", "usernames": others}]
        acl["policies"] = [{"rules": ["weights_writers"], "subjects": ["not_learner"]}]
    return acl


def _j(value: Any) -> str:
    return json.dumps(value)


def make_config(
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    *,
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
    user: str | None = None,
    password: str | None = None,
    usrpwd_file: str | None = None,
    tls: Mapping[str, Any] | None = None,
    access_control: Mapping[str, Any] | str | None = None,
    multicast_scouting: bool = False,
    gossip: bool | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    extra: Mapping[str, Any] | None = None,
) -> zenoh.Config:
    """A zenoh.Config with explicit endpoints and nothing left to discovery.

    mode: "client" (needs `connect`: the router), "peer" (listens on tcp/127.0.0.1:0 unless `listen` is given) or
    "router" (needs `listen`). `connect_timeout_s` bounds how long a client or peer tries to reach `connect`
    before `zenoh.open` fails; a router instead keeps retrying its `connect` endpoints in the background, so
    routers may start in any order. `user`/`password`: zenoh usrpwd authentication towards the router;
    `usrpwd_file`: the router's dictionary (one `user:password` per line). `tls`: keys of `TLS_KEYS`, passed to
    `transport/link/tls`. `access_control`: the zenoh `access_control` section (a mapping or JSON5 text), e.g.
    to let only the learner's user put on `iarl/*/weights`. `gossip`: None = off for clients, on for peers and
    routers (peers behind one router need it to find each other; it never leaves the routers named here).
    `extra`: further `{"json/key/path": value}` insertions for anything else.
    """
    if mode not in MODES:
        raise ValueError(f"invalid mode {mode!r}: choose peer, client or router")
    connect = [check_endpoint(e) for e in connect]
    listen = [check_endpoint(e) for e in listen]
    if mode == "client" and not connect:
        raise ValueError("a client needs a router to connect to: pass --connect tcp/<host>:<port>")
    if mode == "router" and not listen:
        raise ValueError("a router needs an endpoint to listen on: pass --listen tcp/<host>:<port>")
    if mode == "peer" and not listen:
        listen = ["tcp/127.0.0.1:0"]
    if (user is None) != (password is None):
        raise ValueError("give both a user and a password, or neither")
    if connect_timeout_s <= 0:
        raise ValueError("connect_timeout_s must be positive")

    c = zenoh.Config()
    c.insert_json5("mode", _j(mode))
    c.insert_json5("connect/endpoints", _j(connect))
    c.insert_json5("listen/endpoints", _j(listen))
    # Retry quickly: a client started a moment before its router should get in well within its deadline.
    c.insert_json5(
        "connect/retry", _j({"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2})
    )
    if mode != "router":
        c.insert_json5("connect/timeout_ms", _j(int(connect_timeout_s * 1000)))
        c.insert_json5("connect/exit_on_failure", "true")
    # Fail at once, with the OS's reason, when a listen port is taken.
    c.insert_json5("listen/timeout_ms", "0")
    c.insert_json5("listen/exit_on_failure", "true")
    c.insert_json5("scouting/multicast/enabled", _j(bool(multicast_scouting)))
    c.insert_json5("scouting/gossip/enabled", _j(mode != "client" if gossip is None else bool(gossip)))
    c.insert_json5("transport/link/rx/max_message_size", _j(int(max_message_bytes)))
    if user is not None:
        c.insert_json5("transport/auth/usrpwd/user", _j(user))
        c.insert_json5("transport/auth/usrpwd/password", _j(password))
    if usrpwd_file is not None:
        c.insert_json5(
            "transport/auth/usrpwd/dictionary_file", _j(os.path.abspath(check_usrpwd_file(usrpwd_file)))
        )
    for key, value in (tls or {}).items():
        if key not in TLS_KEYS:
            raise ValueError(f"unknown TLS setting {key!r}: use {', '.join(TLS_KEYS)}")
        c.insert_json5(f"transport/link/tls/{key}", _j(value))
    if access_control is not None:
        text = access_control if isinstance(access_control, str) else _j(dict(access_control))
        try:
            c.insert_json5("access_control", text)
        except zenoh.ZError as e:
            raise ValueError(f"invalid access_control section: {_clean(e)}") from None
    for key, value in (extra or {}).items():
        try:
            c.insert_json5(key, _j(value))
        except zenoh.ZError as e:
            raise ValueError(f"invalid zenoh setting {key}={value!r}: {_clean(e)}") from None
    return c


def _clean(e: BaseException) -> str:
    """zenoh's message without the Rust source locations it appends."""
    text = re.sub(r"\s*at /\S+?\.rs:\d+\.?", "", str(e)).strip()
    return " ".join(text.split())


def explain(
    e: BaseException,
    mode: str,
    connect: Sequence[str],
    listen: Sequence[str],
    connect_timeout_s: float,
    auth: bool = False,
) -> SessionError:
    """Turn a zenoh.open failure into a SessionError with one line of what is wrong and what to do."""
    text = str(e)
    if "Address already in use" in text:
        m = re.search(r"bound to ([a-z-]+/\S+?):\s*\[", text)
        where = m.group(1) if m else ", ".join(listen)
        what = "router" if mode == "router" else "process"
        return SessionError(
            "port_in_use", f"{where} is in use: stop the other {what} or pass --listen with another port"
        )
    if "Unable to connect to any of" in text:
        where = ", ".join(connect)
        hints = []
        if auth:
            hints.append("or it rejected this user/password")
        if any(ep.startswith(("tls/", "quic/")) for ep in connect):
            hints.append(
                "or its TLS certificate is not signed by the CA given (--tls-ca), or it refused this "
                "client's certificate"
            )
        hint = f" ({'; '.join(hints)})" if hints else ""
        return SessionError(
            "unreachable",
            f"no Zenoh router answered at {where} within {connect_timeout_s:g} s{hint}: "
            f"start one with `iarl router --listen {connect[0] if connect else 'tcp/127.0.0.1:7447'}` "
            "or pass --connect with its address",
        )
    if "UsrPwd" in text or "dictionary" in text:
        return SessionError("bad_auth", f"user/password setup rejected by zenoh: {_clean(e)}")
    if "invalid socket address" in text or "not supported for" in text or "lookup address" in text:
        return SessionError(
            "bad_endpoint",
            f"bad endpoint in {', '.join([*listen, *connect])}: {_clean(e)} (endpoints look like tcp/127.0.0.1:7447)",
        )
    return SessionError("other", f"zenoh could not open a {mode} session: {_clean(e)}")


def open_session(
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    *,
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
    **config: Any,
) -> zenoh.Session:
    """Open a zenoh session (see `make_config` for the arguments); fail within `connect_timeout_s` (plus a
    few milliseconds) when the router is unreachable, with a SessionError of one clear line.

    A ValueError (bad mode, endpoint, user/password file...) is raised before anything touches the network.
    """
    cfg = make_config(mode, connect, listen, connect_timeout_s=connect_timeout_s, **config)
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as e:
        auth = config.get("user") is not None or config.get("usrpwd_file") is not None
        raise explain(e, mode, connect, listen, connect_timeout_s, auth) from None


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free right now on `host` (for tests and benchmarks that need their own router)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


# --- publishing ---------------------------------------------------------------------------------------------------


def _cc(block: bool) -> zenoh.CongestionControl:
    return zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP


def declare_publisher(
    session: zenoh.Session, key_expr: str, *, block: bool = True, priority: zenoh.Priority | None = None
) -> zenoh.Publisher:
    """A reliable publisher. `block=True`: a put waits while the link's queue is full instead of dropping the
    sample (zenoh closes a link blocked for `transport/link/tx/queue/congestion_control/block/wait_before_close`,
    5 s by default). `block=False` for data where only the latest matters and loss is fine (progress, eval)."""
    return session.declare_publisher(
        key_expr, congestion_control=_cc(block), reliability=zenoh.Reliability.RELIABLE, priority=priority
    )


def put(session: zenoh.Session, key_expr: str, payload: bytes, *, block: bool = True) -> None:
    """One `put` that, by default, waits rather than drops when the link is congested (see declare_publisher)."""
    session.put(key_expr, payload, congestion_control=_cc(block))


# --- bounded hand-off queues -------------------------------------------------------------------------------------


class BoundedQueue(queue.Queue):
    """A queue.Queue whose producer never blocks: `offer` drops an item when the queue is full and counts it.

    policy "drop_oldest": keep the newest items (trajectories: the oldest are the stalest; weights: maxsize=1
    keeps only the latest). "drop_newest": keep what is queued (queries: a dropped query is finalized at once,
    so its caller gets an empty answer rather than waiting out its timeout). `on_drop` is called (no argument,
    outside the lock) for every dropped item, e.g. to increment a metric.

    `max_bytes`: a bound on the sum of `sizeof(item)` (default: `len(item.payload)`, i.e. a `Message`'s bytes)
    as well as on the count, so a stream of maximum-size messages cannot hold `maxsize` x the largest message
    in memory. One item larger than `max_bytes` on its own is dropped.
    """

    def __init__(
        self,
        maxsize: int,
        policy: str = "drop_oldest",
        on_drop: Callable[[], Any] | None = None,
        *,
        max_bytes: int | None = None,
        sizeof: Callable[[Any], int] | None = None,
    ) -> None:
        if maxsize < 1:
            raise ValueError("a bounded queue needs maxsize >= 1")
        if policy not in ("drop_oldest", "drop_newest"):
            raise ValueError(f"invalid policy {policy!r}: choose drop_oldest or drop_newest")
        if max_bytes is not None and max_bytes < 1:
            raise ValueError("max_bytes must be positive")
        super().__init__(maxsize)
        self.policy = policy
        self.on_drop = on_drop
        self.offered = 0
        self.dropped = 0
        self.max_bytes = max_bytes
        self.sizeof = sizeof or _payload_len
        self.bytes = 0  # sum of sizeof over the queued items (kept whether or not max_bytes is set)

    # queue.Queue's storage hooks, called under self.mutex: the byte count follows every put and get
    def _put(self, item: Any) -> None:
        super()._put(item)
        self.bytes += self.sizeof(item)

    def _get(self) -> Any:
        item = super()._get()
        self.bytes -= self.sizeof(item)
        return item

    def offer(self, item: Any) -> bool:
        """Enqueue without blocking. Returns False when `item` itself was dropped (drop_newest and full, or
        larger than max_bytes on its own)."""
        size = self.sizeof(item) if self.max_bytes is not None else 0
        accepted = True
        n_dropped = 0
        with self.mutex:
            self.offered += 1
            if self.max_bytes is not None and size > self.max_bytes:
                accepted = False
                n_dropped = 1
            else:
                while self._qsize() and (
                    self._qsize() >= self.maxsize
                    or (self.max_bytes is not None and self.bytes + size > self.max_bytes)
                ):
                    n_dropped += 1
                    if self.policy == "drop_newest":
                        accepted = False
                        break
                    self._get()  # the oldest goes; unfinished_tasks is unchanged: one out, one in
                    self.unfinished_tasks -= 1
            self.dropped += n_dropped
            if accepted:
                self._put(item)
                self.unfinished_tasks += 1
                self.not_empty.notify()
        if self.on_drop is not None:
            for _ in range(n_dropped):
                self.on_drop()
        return accepted

    def drain(self, max_items: int | None = None) -> list:
        """Everything queued now (at most `max_items`), without blocking."""
        out = []
        while max_items is None or len(out) < max_items:
            try:
                out.append(self.get_nowait())
            except queue.Empty:
                break
        return out


def _payload_len(item: Any) -> int:
    payload = getattr(item, "payload", None)
    return len(payload) if isinstance(payload, bytes | bytearray | memoryview) else 0


@dataclass(frozen=True)
class Message:
    """What a subscriber hands off: the key it arrived on and the payload bytes."""

    key: str
    payload: bytes


def direct(callback: Callable[[Any], Any], drop: Callable[[], Any] | None = None) -> zenoh.handlers.Callback:
    """A zenoh callback run on zenoh's own thread, for callbacks that only copy bytes and never block.

    zenoh-python's default (`indirect=True`) hands every item to a Python thread of the handler's own, and a
    `get` makes a new handler, so each query started a thread: an expert round trip took 2.4-3.8 ms where the
    direct callback takes 0.8-1.2 ms on the same 2 cores (docs/benchmarks.md, "Transport"). Every callback given
    here offers to a bounded queue with `put_nowait`, replies with cached bytes, or copies a payload out.
    """
    return zenoh.handlers.Callback(callback, drop, indirect=False)


# samples zenoh may hold for a queue's copying thread: zenoh's default handler holds 256, which for 4 MiB chunks is
# 1 GiB outside any bound of ours (a flood of 4 MiB puts grew the learner by 337 MiB on a slower machine)
SUBSCRIBER_CHANNEL_SAMPLES = 2


def subscribe_to_queue(
    session: zenoh.Session,
    key_expr: str,
    q: BoundedQueue,
    *,
    max_bytes: int | None = None,
    on_reject: Callable[[str, str], Any] | None = None,
) -> zenoh.Subscriber:
    """Subscribe so that every sample becomes a `Message(key, payload)` offered to `q`, and nothing else holds it.

    zenoh hands samples to a FIFO of `SUBSCRIBER_CHANNEL_SAMPLES`; a thread of this subscriber's own copies each
    out and offers it to `q`, whose bounds (count and bytes) are then the only backlog: when the thread falls
    behind, the full FIFO holds zenoh's receiver back instead of queueing in zenoh's memory. Copying on zenoh's own
    threads instead (`direct`) grew the learner past its bound too, and a chunk is not on a step's path.

    `max_bytes`: larger payloads are not even copied out of zenoh; they are counted through
    `on_reject("oversized", detail)` (e.g. `Rejections.reject`). The subscriber runs until `undeclare()` or
    the session's close, whether or not the returned object is kept.
    """
    sub = session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(SUBSCRIBER_CHANNEL_SAMPLES))

    handler = sub.handler  # received from apart from `sub`, which undeclare() borrows while recv() waits

    def copy_out(_keep_declared: zenoh.Subscriber) -> None:  # a dropped Subscriber would undeclare itself
        while True:
            try:
                sample = handler.recv()
            except zenoh.ZError:  # undeclared, or the session closed
                return
            payload = sample.payload
            if max_bytes is not None and len(payload) > max_bytes:
                if on_reject is not None:
                    on_reject("oversized", f"{len(payload)} bytes on {sample.key_expr}, limit {max_bytes}")
                continue
            q.offer(Message(str(sample.key_expr), payload.to_bytes()))

    threading.Thread(target=copy_out, args=(sub,), name=f"sub {key_expr}", daemon=True).start()
    return sub


def queryable_to_queue(session: zenoh.Session, key_expr: str, q: BoundedQueue) -> zenoh.Queryable:
    """Declare a queryable whose callback only offers the `zenoh.Query` to `q` (use policy drop_newest).

    The worker that takes a query from `q` answers with `query.reply(query.key_expr, payload)` and then calls
    `query.drop()`, which tells the querier no more replies are coming. `undeclare()` the queryable to stop.
    """
    return session.declare_queryable(key_expr, direct(q.offer))


def serve_bytes(
    session: zenoh.Session, key_expr: str, current: Callable[[], bytes | None]
) -> zenoh.Queryable:
    """A queryable answering with `current()` (already-encoded bytes, e.g. the latest weights message), or with
    no reply while it is None. `current` must be a cheap read of a cached value: it runs on zenoh's thread."""

    def on_query(query: zenoh.Query) -> None:
        data = current()
        if data is not None:
            query.reply(query.key_expr, data)
        query.drop()

    return session.declare_queryable(key_expr, direct(on_query))


# --- queries with a deadline -------------------------------------------------------------------------------------

_DONE = object()


def query(
    session: zenoh.Session,
    selector: str,
    *,
    timeout_s: float,
    payload: bytes | None = None,
    indirect: bool = False,
    attachment: bytes | None = None,
) -> bytes | None:
    """Ask `selector` and return the payload of the first successful reply, or None when nobody answered
    within `timeout_s`, every queryable declined, or one replied with an error. `attachment` travels beside the
    payload (the actor's pair tag, iarl.wire.pair_key).

    The deadline is enforced here as well as by zenoh, and the query is cancelled once answered or late.
    `indirect=True` takes zenoh-python's default handler thread instead of `direct` (`iarl bench transport`
    compares the two).
    """
    if timeout_s <= 0:
        raise ValueError("timeout_s must be positive")
    # a few replies at most are held: the first good one ends the wait
    replies: queue.Queue = queue.Queue(maxsize=64)
    token = zenoh.CancellationToken()

    def on_reply(reply: zenoh.Reply) -> None:
        ok = reply.ok
        item = ok.payload.to_bytes() if ok is not None else None
        if item is None:
            log.debug("query %s: error reply %r", selector, reply.err.payload.to_bytes()[:200])
        with contextlib.suppress(queue.Full):
            replies.put_nowait(item)

    def on_done() -> None:
        with contextlib.suppress(queue.Full):
            replies.put_nowait(_DONE)

    deadline = time.monotonic() + timeout_s
    session.get(
        selector,
        zenoh.handlers.Callback(on_reply, on_done) if indirect else direct(on_reply, on_done),
        payload=payload,
        attachment=attachment,
        timeout=timeout_s,
        consolidation=zenoh.ConsolidationMode.NONE,  # deliver each reply at once, do not wait for the last one
        cancellation_token=token,
    )
    try:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                item = replies.get(timeout=remaining)
            except queue.Empty:
                return None
            if item is _DONE:
                return None
            if item is not None:
                return item
    finally:
        token.cancel()


# --- liveliness --------------------------------------------------------------------------------------------------


def declare_alive(session: zenoh.Session, run: str, role: str, name: str) -> zenoh.LivelinessToken:
    """Announce `iarl/<run>/alive/<role>/<name>` while the session lives. Keep the token referenced: zenoh
    undeclares a token when it is garbage-collected."""
    return session.liveliness().declare_token(keys.alive(run, role, name))


def alive_names(session: zenoh.Session, run: str, role: str, *, timeout_s: float = 1.0) -> list[str]:
    """The names of `role` alive now, sorted (an empty list when none answered within `timeout_s`).

    For one-off checks (a CLI, a start-up wait). Ask from a session that has no liveliness subscriber on these
    keys: with zenoh 1.10 such a session answered about a third of these queries at once and empty (seen in
    experiments); a process that watches presence keeps its own set from `watch_alive` instead.
    """
    names = set()
    # the reply channel closes when the query ends, at the latest at its timeout
    for reply in session.liveliness().get(keys.alive_all(run, role), timeout=timeout_s):
        if reply.ok is not None:
            try:
                names.add(keys.parse_alive_key(run, str(reply.ok.key_expr))[1])
            except ValueError:
                continue
    return sorted(names)


def watch_alive(session: zenoh.Session, run: str, role: str | None, q: BoundedQueue) -> zenoh.Subscriber:
    """Offer `(role, name, alive: bool)` to `q` whenever a token of `role` (any role if None) appears or goes;
    tokens alive before the call are reported first (history)."""

    def on_sample(sample: zenoh.Sample) -> None:
        try:
            r, name = keys.parse_alive_key(run, str(sample.key_expr))
        except ValueError:
            return
        q.offer((r, name, sample.kind == zenoh.SampleKind.PUT))

    return session.liveliness().declare_subscriber(keys.alive_all(run, role), on_sample, history=True)


def wait_until(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.02) -> bool:
    """Poll `predicate` until it holds or `timeout_s` passes; return whether it held."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)
