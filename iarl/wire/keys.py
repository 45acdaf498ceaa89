"""Zenoh key expressions of one run (docs/architecture.md, "Wire").

Everything of a run lives under `iarl/<run>/`, so two runs sharing a router never see each other's traffic:

    iarl/<run>/traj/<actor>            trajectory chunks, put by an actor
    iarl/<run>/weights                 weights broadcast, put by the learner
    iarl/<run>/weights/latest          queryable served by the learner: a late joiner asks for the current weights
    iarl/<run>/expert/<actor>          queryable served by the expert of one actor
    iarl/<run>/eval                    evaluation results, put by the evaluator
    iarl/<run>/ack/<actor>             which chunk sequence numbers the learner took, put by the learner
    iarl/<run>/status/<role>           small progress messages of a service
    iarl/<run>/grant/<actor>           queryable served by the learner (on grant/*): frames this actor may fly
                                       (iarl.flow); per actor so the router's ACL lets X ask for X's grants only
    iarl/<run>/alive/<role>/<name>     liveliness tokens: a dead peer is seen, not waited on
    iarl/<run>/episode/<actor>         how each training episode of an actor ended (kept or dropped), put by it
    iarl/<run>/telemetry/<actor>       what one actor's drone is doing, at most ~10 Hz (the pilot console)

Names are validated here, once, because a name with `/`, `*`, `$` or `?` would silently widen a key expression
(an actor called `*` would subscribe to everyone's trajectories).
"""

from __future__ import annotations

import re

PREFIX = "iarl"
NAME_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
# the roles the services use; any valid name is accepted, so a tool can announce itself too
ROLES = ("router", "learner", "actor", "expert", "evaluator")


def check_name(name: object, what: str = "name") -> str:
    """Return `name` if it is 1-64 characters of letters, digits, `_` or `-`; raise ValueError otherwise."""
    if not isinstance(name, str) or NAME_RE.fullmatch(name) is None:
        raise ValueError(
            f"invalid {what} {name!r}: use 1 to 64 characters from A-Z a-z 0-9 _ - (no '/', '*', spaces or dots)"
        )
    return name


def check_role(role: object) -> str:
    return check_name(role, "role")


def run_prefix(run: str) -> str:
    return f"{PREFIX}/{check_name(run, 'run name')}"


def traj(run: str, actor: str) -> str:
    return f"{run_prefix(run)}/traj/{check_name(actor, 'actor name')}"


def traj_all(run: str) -> str:
    """What the learner subscribes to: every actor's chunks."""
    return f"{run_prefix(run)}/traj/*"


def weights(run: str) -> str:
    return f"{run_prefix(run)}/weights"


def weights_latest(run: str) -> str:
    return f"{run_prefix(run)}/weights/latest"


def expert(run: str, actor: str) -> str:
    return f"{run_prefix(run)}/expert/{check_name(actor, 'actor name')}"


def grant(run: str, actor: str) -> str:
    """Where `actor` asks the learner for frames before it flies more (flow control, iarl.flow).

    One key per actor rather than one `grant` key with the actor's name in the payload: the router's access
    rules can then allow actor X only `grant/X` (iarl.wire.acl), so a login cannot spend or write off another
    actor's grant; the learner checks the payload's name against the key (`actor_of_grant_key`).
    """
    return f"{run_prefix(run)}/grant/{check_name(actor, 'actor name')}"


def grant_all(run: str) -> str:
    """What the learner's grant queryable is declared on: every actor's grant key."""
    return f"{run_prefix(run)}/grant/*"


def eval_results(run: str) -> str:
    return f"{run_prefix(run)}/eval"


def ack(run: str, actor: str) -> str:
    return f"{run_prefix(run)}/ack/{check_name(actor, 'actor name')}"


def telemetry(run: str, actor: str) -> str:
    """One actor's live telemetry (iarl.wire.telemetry): put best-effort, read by `iarl console`."""
    return f"{run_prefix(run)}/telemetry/{check_name(actor, 'actor name')}"


def actor_of_telemetry_key(run: str, key: str) -> str:
    return _last(run, key, "telemetry")


def status(run: str, role: str) -> str:
    """Small progress messages of one service (e.g. the learner's, shown by `iarl up`)."""
    return f"{run_prefix(run)}/status/{check_role(role)}"


def alive(run: str, role: str, name: str) -> str:
    return f"{run_prefix(run)}/alive/{check_role(role)}/{check_name(name, f'{role} name')}"


def alive_all(run: str, role: str | None = None) -> str:
    """Liveliness selector for one role (or every role when `role` is None)."""
    if role is None:
        return f"{run_prefix(run)}/alive/*/*"
    return f"{run_prefix(run)}/alive/{check_role(role)}/*"


def _last(run: str, key: str, middle: str) -> str:
    """The last chunk of `iarl/<run>/<middle>/<x>`; ValueError if `key` has another shape."""
    head = f"{run_prefix(run)}/{middle}/"
    key = str(key)
    if not key.startswith(head):
        raise ValueError(f"key {key!r} is not under {head!r}")
    return check_name(key[len(head) :], "name in key")


def actor_of_traj_key(run: str, key: str) -> str:
    """The actor a trajectory key names: the learner checks it against the chunk's own `actor` field."""
    return _last(run, key, "traj")


def episode(run: str, actor: str) -> str:
    return f"{run_prefix(run)}/episode/{check_name(actor, 'actor name')}"


def episode_all(run: str) -> str:
    """What the learner subscribes to: every actor's episode ends."""
    return f"{run_prefix(run)}/episode/*"


def actor_of_episode_key(run: str, key: str) -> str:
    return _last(run, key, "episode")


def actor_of_ack_key(run: str, key: str) -> str:
    return _last(run, key, "ack")


def actor_of_grant_key(run: str, key: str) -> str:
    """The actor a grant query's key names; ValueError for a wildcard (`grant/*`) or another shape."""
    return _last(run, key, "grant")


def parse_alive_key(run: str, key: str) -> tuple[str, str]:
    """(role, name) of a liveliness token key."""
    head = f"{run_prefix(run)}/alive/"
    key = str(key)
    if not key.startswith(head):
        raise ValueError(f"key {key!r} is not under {head!r}")
    parts = key[len(head) :].split("/")
    if len(parts) != 2:
        raise ValueError(f"liveliness key {key!r} is not {head}<role>/<name>")
    return check_role(parts[0]), check_name(parts[1], "name in key")


MAX_DRONES = 64  # drones of one actor (`iarl actor --envs`): what one expert batch query may hold


def drone_count(text: str) -> int:
    """`--envs K`: 1..MAX_DRONES simulated drones per actor, as an argparse type (a bad value is one line, exit 2)."""
    import argparse

    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= k <= MAX_DRONES:
        raise argparse.ArgumentTypeError(f"{k} drones: choose 1..{MAX_DRONES}")
    return k


def drone_names(actor: str, envs: int) -> list[str]:
    """The drones of actor `actor` (`iarl actor --envs K`): itself when it flies one (a single-drone actor's keys
    are unchanged), else `<actor>-0` .. `<actor>-<K-1>`; each keys that drone's chunks, grants, acks, episodes and
    telemetry, as an actor's name does."""
    if envs < 1:
        raise ValueError(f"an actor flies at least one drone, not {envs}")
    names = [actor] if envs == 1 else [f"{actor}-{k}" for k in range(envs)]
    for n in names:
        check_name(n, "drone name")
    return names
