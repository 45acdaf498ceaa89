"""The wire layer (docs/architecture.md, "Wire"): key expressions, the msgpack codec, and Zenoh sessions.

    from iarl.wire import codec, keys, session

`keys` and `codec` do not touch the network; `session` builds configs with explicit endpoints, opens sessions
with deadlines, and hands every received sample to a bounded queue.
"""

from iarl.wire import codec, keys, session
from iarl.wire.codec import WireError
from iarl.wire.session import BoundedQueue, Message, SessionError, open_session

__all__ = ["BoundedQueue", "Message", "SessionError", "WireError", "codec", "keys", "open_session", "session"]
