"""Per-role access control of one run, default deny, as a zenoh 1.x `access_control` section.

Every service of a run logs in with its own user name (usrpwd authentication, optionally over TLS); the router
then applies these rules to every message a session sends it (`ingress`) and every message it forwards to the
session (`egress`). Zenoh matches a message's key expression by *inclusion* in a rule's key expressions, so
with `default_permission: "deny"` a wildcard such as `**`, `iarl/**` or `iarl/<run>/*` is refused: it is not
included in any of the exact keys allowed below. (A deny-list cannot do this: `**` is not included in
`iarl/*/weights` either, so a deny rule on the weights key never matches a put on `**`.)

Identities and what each may do (R = iarl/<run>):

    learner      put weights, status/learner, ack/*; serve weights/latest and grant/*; receive traj/* and
                 episode/*
    actor X      put traj/D, episode/D and telemetry/D; its liveliness token; ask expert/X, weights/latest, grant/D; receive weights,
                 ack/D, status/learner, depth/X; watch the learner's liveliness; D is each of its drones (X itself when it
                 flies one, X-0 .. X-<K-1> with `--envs K`)
    expert of X  serve expert/X (only actor X may ask it); receive telemetry/X and eval (the pilot console)
    evaluator    put eval; ask weights/latest; receive weights and status/learner
    watcher      receive status/learner and eval (iarl up's status line); watch liveliness
    depth of X   put depth/X (the MAVSDK actor's depth camera bridge)
    console of X `iarl up --console`'s pilot console, X's expert in place of `expert serve`: serve expert/X
                 (only actor X may ask it), its liveliness token as X's expert; receive telemetry/X and eval
    viewer of X  a watch-only console (`iarl up --console` for an algorithm without an expert): receive
                 telemetry/X and eval, nothing else

A publisher is told of the subscribers it may reach (`declare_subscriber` egress): zenoh 1.x clients filter on
the writer's side, so a declared publisher that is never told of a subscriber sends nothing (seen in tests).
Declarations are filtered too: a session may only declare subscribers, queryables and liveliness tokens on the
keys above, so an actor cannot declare a `**` queryable to answer another actor's weights/latest or expert
query. See deploy/README.md for what this does not guarantee.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from iarl.wire import keys

ROLES = ("learner", "actor", "expert", "evaluator", "watcher", "depth", "console", "viewer")
_PER_ACTOR = ("actor", "expert", "depth", "console", "viewer")


@dataclass(frozen=True)
class Identity:
    """One login of the cluster: `user` acts as `role` (for actor, expert and depth: on behalf of `actor`)."""

    user: str
    role: str
    actor: str | None = None
    # an actor's drones (`iarl actor --envs K`): the names its chunks, episodes, telemetry, acks and grants are
    # keyed by; empty for a single-drone actor, whose one drone is the actor itself
    drones: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        keys.check_name(self.user, "user name")
        if self.role not in ROLES:
            raise ValueError(f"invalid role {self.role!r}: choose one of {', '.join(ROLES)}")
        if (self.role in _PER_ACTOR) != (self.actor is not None):
            raise ValueError(f"role {self.role} {'needs' if self.actor is None else 'takes no'} actor name")
        if self.actor is not None:
            keys.check_name(self.actor, "actor name")
        if self.drones and self.role != "actor":
            raise ValueError(f"role {self.role} takes no drones")
        for d in self.drones:
            keys.check_name(d, "drone name")

    @property
    def drone_names(self) -> tuple[str, ...]:
        return self.drones or ((self.actor,) if self.actor is not None else ())


def cluster_identities(
    actors: Sequence[str],
    *,
    experts: bool = True,
    depth: bool = False,
    console: str | None = None,
    console_flies: bool = True,
    drones: dict[str, Sequence[str]] | None = None,
) -> list[Identity]:
    """The logins `iarl up` makes: learner, actor<i> (user = the actor's name), expert<i>, evaluator, watcher.

    `console`: the actor whose pilot console `iarl up --console` starts, as console<i>. With `console_flies`
    it is that actor's expert, so it replaces expert<i> (one identity answers actor i, the one running);
    without (an algorithm whose actors ask no expert) it is a viewer beside the others. `drones`: the drones
    of each actor that flies more than one (`iarl actor --envs K`).
    """
    if console is not None and console not in actors:
        raise ValueError(f"console actor {console!r} is not one of {', '.join(actors)}")
    out = [Identity("learner", "learner")]
    for i, a in enumerate(actors):
        out.append(Identity(a, "actor", a, tuple((drones or {}).get(a, ()))))
        flown_by_console = a == console and console_flies
        if experts and not flown_by_console:
            out.append(Identity(_per_actor_user("expert", i, a), "expert", a))
        if a == console:
            out.append(
                Identity(_per_actor_user("console", i, a), "console" if console_flies else "viewer", a)
            )
        if depth:
            out.append(Identity(f"depth-{a}", "depth", a))
    out += [Identity("evaluator", "evaluator"), Identity("watcher", "watcher")]
    return out


def _per_actor_user(role: str, i: int, actor: str) -> str:
    return f"{role}{i}" if actor == f"actor{i}" else f"{role}-{actor}"


def console_user(actors: Sequence[str], actor: str) -> str:
    """The console's login in `cluster_identities(actors, console=actor)`."""
    return _per_actor_user("console", list(actors).index(actor), actor)


# (messages, flow, key suffixes under R) per role; "{a}" is the actor's name
_IN, _OUT = "ingress", "egress"
_PERMS: dict[str, list[tuple[tuple[str, ...], str, tuple[str, ...]]]] = {
    "learner": [
        (("put",), _IN, ("weights", "status/learner", "ack/*")),
        (("declare_subscriber",), _OUT, ("weights", "status/learner", "ack/*")),
        (("declare_queryable", "reply"), _IN, ("weights/latest", "grant/*")),
        (("query",), _OUT, ("weights/latest", "grant/*")),
        (("declare_subscriber",), _IN, ("traj/*", "episode/*")),
        (("put",), _OUT, ("traj/*", "episode/*")),
        (("liveliness_token",), _IN, ("alive/learner/learner",)),
    ],
    # "{d}": each of the actor's drones (itself when it flies one)
    "actor": [
        (("put",), _IN, ("traj/{d}", "episode/{d}", "telemetry/{d}")),
        (("declare_subscriber",), _OUT, ("telemetry/{d}",)),
        # the learner's subscribers are declared on traj/* and episode/*: the declaration's key must be included
        # in the rule's
        (("declare_subscriber",), _OUT, ("traj/*", "episode/*")),
        (("declare_subscriber",), _IN, ("weights", "ack/{d}", "status/learner", "depth/{a}")),
        (("put",), _OUT, ("weights", "ack/{d}", "status/learner", "depth/{a}")),
        # its own grant key only: a grant request names its actor, and the learner believes the key (iarl.flow)
        (("query",), _IN, ("expert/{a}", "weights/latest", "grant/{d}")),
        # the learner's grant queryable is declared on grant/*, included in no narrower rule (as traj/* above)
        (("declare_queryable",), _OUT, ("expert/{a}", "weights/latest", "grant/*")),
        (("reply",), _OUT, ("expert/{a}", "weights/latest", "grant/{d}")),
        (("liveliness_token",), _IN, ("alive/actor/{a}",)),
        (("declare_liveliness_subscriber", "liveliness_query"), _IN, ("alive/learner/*",)),
        (("liveliness_token",), _OUT, ("alive/learner/*",)),
    ],
    "expert": [
        (("declare_queryable", "reply"), _IN, ("expert/{a}",)),
        # the pilot console (iarl console) is an actor's expert too: it watches that drone and the results
        (("declare_subscriber",), _IN, ("telemetry/{a}", "eval")),
        (("put",), _OUT, ("telemetry/{a}", "eval")),
        (("query",), _OUT, ("expert/{a}",)),
        (("liveliness_token",), _IN, ("alive/expert/{a}",)),
    ],
    "evaluator": [
        (("put",), _IN, ("eval",)),
        (("declare_subscriber",), _OUT, ("eval",)),
        (("declare_subscriber",), _IN, ("weights", "status/learner")),
        (("put",), _OUT, ("weights", "status/learner")),
        (("query",), _IN, ("weights/latest",)),
        (("declare_queryable",), _OUT, ("weights/latest",)),
        (("reply",), _OUT, ("weights/latest",)),
        (("liveliness_token",), _IN, ("alive/evaluator/evaluator",)),
    ],
    "watcher": [
        (("declare_subscriber",), _IN, ("status/learner", "eval")),
        (("put",), _OUT, ("status/learner", "eval")),
        (("declare_liveliness_subscriber", "liveliness_query"), _IN, ("alive/*/*",)),
        (("liveliness_token",), _OUT, ("alive/*/*",)),
    ],
    "depth": [
        (("put",), _IN, ("depth/{a}",)),
        (("declare_subscriber",), _OUT, ("depth/{a}",)),
    ],
    # what services/console/main.py declares, and nothing more: the expert's queryable and token, two subscribers
    "console": [
        (("declare_queryable", "reply"), _IN, ("expert/{a}",)),
        (("query",), _OUT, ("expert/{a}",)),
        (("liveliness_token",), _IN, ("alive/expert/{a}",)),
        (("declare_subscriber",), _IN, ("telemetry/{a}", "eval")),
        (("put",), _OUT, ("telemetry/{a}", "eval")),
    ],
    "viewer": [
        (("declare_subscriber",), _IN, ("telemetry/{a}", "eval")),
        (("put",), _OUT, ("telemetry/{a}", "eval")),
    ],
}


def role_rules(run: str, ident: Identity) -> list[dict[str, Any]]:
    """The allow rules of one identity (ids prefixed by its user name)."""
    prefix = keys.run_prefix(run)
    out = []
    for i, (messages, flow, suffixes) in enumerate(_PERMS[ident.role]):
        out.append(
            {
                "id": f"{ident.user}-{i}",
                "messages": list(messages),
                "flows": [flow],
                "permission": "allow",
                "key_exprs": [
                    f"{prefix}/{s.format(a=ident.actor, d=d)}"
                    for s in suffixes
                    for d in (ident.drone_names if "{d}" in s else ("",))
                ],
            }
        )
    return out


def cluster_acl(run: str, identities: Sequence[Identity]) -> dict[str, Any]:
    """The router's `access_control` section: default deny; each identity allowed only its own keys."""
    users = [i.user for i in identities]
    dup = sorted({u for u in users if users.count(u) > 1})
    if dup:
        raise ValueError(f"user name(s) {', '.join(dup)} given to more than one identity")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for ident in identities:
        mine = role_rules(run, ident)
        rules += mine
        subjects.append({"id": f"user-{ident.user}", "usernames": [ident.user]})
        policies.append(
            {
                "id": f"policy-{ident.user}",
                "rules": [r["id"] for r in mine],
                "subjects": [f"user-{ident.user}"],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def identities_from_json(data: Sequence[Mapping[str, Any]]) -> list[Identity]:
    return [
        Identity(str(d["user"]), str(d["role"]), d.get("actor"), tuple(str(x) for x in d.get("drones", ())))
        for d in data
    ]
