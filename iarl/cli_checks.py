"""The `iarl` command line's checks: argparse types for every count, port, seed and algorithm list, the table
that gives each verb's flags their type (`FLAG_TYPES`), and the checks run after parsing (`iarl up`'s ports).
A bad value is one line and exit 2 before any work starts (docs/architecture.md, "Roles")."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def count(lo: int, hi: int | None = None, why: str = "") -> Callable[[str], int]:
    """An argparse type: a whole number in lo..hi (hi None: no upper bound); `why` explains the bound."""

    def check(text: str) -> int:
        n = _whole(text)
        if n < lo or (hi is not None and n > hi):
            bound = f"{lo}..{hi}" if hi is not None else f"at least {lo}"
            raise argparse.ArgumentTypeError(
                f"{n} is out of range: choose {bound}{f' ({why})' if why else ''}"
            )
        return n

    check.__name__ = "count"
    return check


def number(zero_ok: bool) -> Callable[[str], float]:
    """An argparse type: a finite number > 0 (durations, rates, sizes), or >= 0 where zero means "at once"."""

    def check(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(x) or x < 0 or (x == 0 and not zero_ok):
            raise argparse.ArgumentTypeError(
                f"{text} is out of range: choose a number {'>=' if zero_ok else '>'} 0"
            )
        return x

    check.__name__ = "number"
    return check


PORT_MAX = 65535


def port(text: str) -> int:
    """An argparse type: a TCP port, 1..65535."""
    n = _whole(text)
    if not 1 <= n <= PORT_MAX:
        raise argparse.ArgumentTypeError(f"{n} is not a TCP port: choose 1..{PORT_MAX}")
    return n


def port_or_off(text: str) -> int:
    """An argparse type: a TCP port, or 0 for none (`--metrics-port 0`: no /metrics)."""
    n = _whole(text)
    if not 0 <= n <= PORT_MAX:
        raise argparse.ArgumentTypeError(f"{n} is not a TCP port: choose 1..{PORT_MAX}, or 0 for none")
    return n


def _names(text: str, flag_what: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"{text!r} names no {flag_what}: pass a comma-separated list")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"{flag_what} {', '.join(twice)} named twice")
    return names


def seed_list(text: str) -> str:
    """An argparse type: comma-separated non-negative seeds, each once; returns the text as given (the verb
    parses it as before)."""
    for s in _names(text, "seed"):
        if not s.isdigit():  # numpy's generators take non-negative seeds only
            raise argparse.ArgumentTypeError(f"seed {s!r} is not a non-negative whole number")
    return text


def algo_name(text: str) -> str:
    """An argparse type: one algorithm of iarl.algorithms' table."""
    from iarl.algorithms import NAMES

    if text not in NAMES:
        raise argparse.ArgumentTypeError(f"unknown algorithm {text!r}: choose from {', '.join(NAMES)}")
    return text


def algo_list(text: str) -> str:
    """An argparse type: comma-separated algorithms of the table, each once; returns the text as given."""
    for name in _names(text, "algorithm"):
        algo_name(name)
    return text


def drone_list(text: str) -> str:
    """An argparse type: comma-separated drone counts (`iarl bench --envs`); returns the text as given."""
    from iarl.wire.keys import drone_count

    for k in _names(text, "drone count"):
        drone_count(k)
    return text


def drones_or_auto(text: str) -> str:
    """An argparse type: `auto` or a drone count (`iarl study --envs`, passed on to every pair's `iarl up`)."""
    from iarl.wire.keys import drone_count

    if text != "auto":
        drone_count(text)
    return text


def _split_scenes() -> int:
    from iarl.config import ScenarioConfig

    s = ScenarioConfig()
    return s.n_scenes - s.n_train  # the test split's scenes; the validation split has as many


def _scenes(text: str) -> int:
    return count(1, _split_scenes(), "the split's scenes")(text)


def _all_scenes(text: str) -> int:
    from iarl.config import ScenarioConfig

    return count(1, ScenarioConfig().n_scenes, "the scenes there are")(text)


_scenes.__name__ = _all_scenes.__name__ = "count"

POSITIVE, NON_NEGATIVE = count(1), count(0)


def open_fraction(text: str) -> float:
    """An argparse type: a number strictly between 0 and 1 (a held-out share)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not between 0 and 1 (exclusive)")
    return v


NICE = count(0, 19, "niceness added: 0 runs level with training, 19 lowest")
# G's held-out score needs frames: episodes hold at most 300 frames and the last 20% of episodes are held out,
# so five episodes are the fewest that always leave one to score (fewer fitted G on nothing: log-loss nan)
GATE_FRAMES = count(1500, why="five 300-frame episodes, so the held-out 20% is not empty")

# flag -> type for every verb that has the flag ("*"), then by verb (the path of subcommands)
FLAG_TYPES: dict[str, dict[str, Callable[[str], object]]] = {
    "*": {
        "--seed": count(0, why="numpy's generators take non-negative seeds"),
        "--port": port,
        "--console-port": port,
        "--metrics-port": port_or_off,
        "--connect-timeout": number(zero_ok=False),
    },
    "gate fit": {"--frames": GATE_FRAMES},
    "expert check": {"--scenes": _all_scenes},
    "expert serve": {"--max-query-age": number(zero_ok=False)},
    "bench": {
        "--seconds": number(zero_ok=False),
        "--rounds": POSITIVE,
        "--frames": count(25, why="one chunk"),
        "--actors": POSITIVE,
        "--envs": drone_list,
    },
    "learner": {
        "--iteration-frames": POSITIVE,
        "--epochs": POSITIVE,
        "--total-frames": POSITIVE,
        "--threads": POSITIVE,
        "--linger": number(zero_ok=True),
        "--max-lag": NON_NEGATIVE,
        "--queue": POSITIVE,
        "--queue-mb": number(zero_ok=False),
        "--grant-frames": POSITIVE,
        "--grant-lease": number(zero_ok=False),
    },
    "actor": {
        "--expert-timeout": number(zero_ok=False),
        "--expert-wait": number(zero_ok=True),
        "--weights-wait": number(zero_ok=True),
        "--max-episodes": NON_NEGATIVE,
        "--max-steps": POSITIVE,
        "--max-lag": NON_NEGATIVE,
    },
    "evaluator": {
        "--every": POSITIVE,
        "--nice": NICE,
        "--max-yield": number(zero_ok=True),
        "--scenes": _scenes,
        "--max-evals": NON_NEGATIVE,
        "--weights-wait": number(zero_ok=True),
    },
    "up": {
        "--actors": POSITIVE,
        "--total-frames": POSITIVE,
        "--iteration-frames": POSITIVE,
        "--epochs": POSITIVE,
        "--eval-scenes": _scenes,
        "--eval-every": POSITIVE,
        "--eval-nice": NICE,
    },
    "eval": {"--scenes": _scenes, "--episodes-per-scene": POSITIVE},
    "finetune": {"--epochs": POSITIVE, "--holdout": open_fraction},
    "secrets": {"--actors": POSITIVE},
    "study": {
        "--algos": algo_list,
        "--seeds": seed_list,
        "--total-frames": POSITIVE,
        "--iteration-frames": POSITIVE,
        "--actors": POSITIVE,
        "--envs": drones_or_auto,
        "--eval-scenes": _scenes,
        "--eval-every": POSITIVE,
        "--eval-nice": NICE,
        "--final-episodes": NON_NEGATIVE,
        "--max-pairs": NON_NEGATIVE,
    },
    "ablate": {"--algo": algo_name, "--total-frames": POSITIVE, "--threads": POSITIVE, "--window": POSITIVE},
    "console": {
        "--stale": number(zero_ok=False),
        "--pace": number(zero_ok=False),  # a positive multiple of real time
        "--max-fps": number(zero_ok=False),  # a positive rate
    },
}


def check_flag_values(parser: argparse.ArgumentParser, path: str = "") -> None:
    """Lay FLAG_TYPES over every verb's parser (recursively through sub-verbs)."""
    rules = {**FLAG_TYPES["*"], **FLAG_TYPES.get(path, {})} if path else {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                check_flag_values(sub, f"{path} {name}".strip())
            continue
        if action.nargs == 0 or action.choices is not None:  # switches and choices check themselves
            continue
        for opt in action.option_strings:
            if opt in rules:
                action.type = rules[opt]


UP_METRICS_OFFSETS = {"learner": 0, "evaluator": 1, "console": 2, "actors": 10, "experts": 20, "router": 30}


def up_port_span(actors: int) -> int:
    """The highest offset over --metrics-port that `iarl up` gives a service (services/up.py,
    `service_commands` and `router_command`: UP_METRICS_OFFSETS, actor i at 10 + i, its expert at 20 + i)."""
    return max(UP_METRICS_OFFSETS["router"], UP_METRICS_OFFSETS["experts"] + actors - 1)


def check_up_ports(args: argparse.Namespace) -> str | None:
    """What is wrong with `iarl up`'s metrics ports as a whole (one line), or None."""
    mport = getattr(args, "metrics_port", 0)
    if not mport:
        return None
    # actor i's port is expert (i - 10)'s, and expert 10's the router's: a child would fail on a taken port
    per_block = UP_METRICS_OFFSETS["experts"] - UP_METRICS_OFFSETS["actors"]
    if args.actors > per_block:
        return (
            f"--metrics-port with {args.actors} actors: iarl up numbers at most {per_block} actors' metrics ports "
            "apart (actor i at +10+i, its expert at +20+i, the router at +30); pass --metrics-port 0"
        )
    top = mport + up_port_span(args.actors)
    if top > PORT_MAX:
        return (
            f"--metrics-port {mport}: iarl up gives its services the ports {mport}..{top} (metrics port + "
            f"0..{top - mport}); choose 1..{PORT_MAX - (top - mport)}, or 0 for none"
        )
    o = UP_METRICS_OFFSETS
    offsets = {o["learner"], o["evaluator"], o["console"], o["router"]}
    offsets |= {o[group] + i for group in ("actors", "experts") for i in range(args.actors)}
    for flag, other in (
        ("--port", args.port),
        ("--console-port", args.console_port if args.console is not None else None),
    ):
        if other is not None and other - mport in offsets:
            return f"{flag} {other} is one of the metrics ports iarl up derives from --metrics-port {mport}"
    return None


POST_PARSE_CHECKS: dict[str, Callable[[argparse.Namespace], str | None]] = {"up": check_up_ports}
