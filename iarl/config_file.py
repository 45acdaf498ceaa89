"""`iarl up --config FILE` and `iarl study NAME --config FILE`: a run's flags from a TOML, YAML or JSON file.

The file's keys are the verb's flags (`total_frames` or `total-frames`), its values what the flag takes: a list
for a flag given several times (`sim = ["goal_feature=route"]`) or for a comma-separated one (`algos`). A run's
own `config.json` is such a file (its `args`), so `iarl up --config runs/R/config.json` runs it again (add
`--run NEW` to start afresh beside it).

The file is turned into command-line flags placed before the ones typed, so every value goes through the same
argparse types and checks as a typed one, and a flag on the command line wins (argparse keeps the last value;
for `--sim`, the last override of a field wins). An unknown key is one line, exit 2, before any work starts.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

SUFFIXES = (".toml", ".yaml", ".yml", ".json")


class ConfigFileError(ValueError):
    """A config file that cannot be read or names what the verb does not take: one line for the user."""


def load(path: Path) -> dict[str, Any]:
    """The flags a file holds: its top level, or the `args` of a run's config.json."""
    if path.suffix not in SUFFIXES:
        raise ConfigFileError(f"--config {path}: the file must be one of {', '.join(SUFFIXES)}")
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigFileError(f"--config {path}: {e.strerror or e}") from None
    if path.suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ConfigFileError(f"--config {path}: not valid YAML: {e}") from None
    else:
        try:
            if path.suffix == ".json":
                data = json.loads(text)
            else:
                try:
                    import tomllib
                except ModuleNotFoundError:  # Python 3.10
                    import tomli as tomllib
                data = tomllib.loads(text)
        except ValueError as e:  # json's and tomllib's decode errors are ValueErrors
            raise ConfigFileError(f"--config {path}: not valid {path.suffix[1:].upper()}: {e}") from None
    if not isinstance(data, dict):
        raise ConfigFileError(f"--config {path}: want a table of flags, got {type(data).__name__}")
    if isinstance(data.get("args"), dict) and "config" in data:  # a run's own config.json
        data = data["args"]
    return data


def as_flags(data: dict[str, Any], parser: argparse.ArgumentParser, path: Path) -> list[str]:
    """The command-line flags that set `data` on `parser`'s verb."""
    by_dest = {a.dest: a for a in parser._actions if a.option_strings}
    out: list[str] = []
    for key, value in data.items():
        action = by_dest.get(str(key).replace("-", "_"))
        if action is not None and action.dest == "config":
            continue  # a run's config.json names the file it was run from: its flags are already here
        if action is None or action.dest == "help":
            known = ", ".join(sorted(d for d in by_dest if d not in ("config", "help")))
            raise ConfigFileError(f"--config {path}: unknown key {key!r}; {parser.prog} takes {known}")
        flag = action.option_strings[-1]
        if value is None:
            continue  # a flag left at its default (a run's config.json records them as null)
        if isinstance(action, argparse._StoreTrueAction):
            if not isinstance(value, bool):
                raise ConfigFileError(f"--config {path}: {key} must be true or false")
            out += [flag] if value else []
        elif isinstance(action, argparse._AppendAction):
            for item in value if isinstance(value, list) else [value]:
                out += [flag, str(item)]
        elif isinstance(value, list):
            out += [flag, ",".join(str(v) for v in value)]
        elif isinstance(value, (dict, bool)):
            raise ConfigFileError(f"--config {path}: {key} takes a single value, got {value!r}")
        else:
            out += [flag, str(value)]
    return out


def expand(argv: Sequence[str], verb: str, parser: argparse.ArgumentParser) -> list[str]:
    """`argv` (after `iarl`) with `--config FILE` replaced by the flags the file holds, placed right after the
    verb so that the flags typed after them win."""
    argv = list(argv)
    for i, arg in enumerate(argv):
        if arg == "--config" or arg.startswith("--config="):
            if arg == "--config":
                if i + 1 >= len(argv):
                    raise ConfigFileError("--config needs a file")
                path, rest = Path(argv[i + 1]), argv[:i] + argv[i + 2 :]
            else:
                path, rest = Path(arg.split("=", 1)[1]), argv[:i] + argv[i + 1 :]
            at = rest.index(verb) + 1
            return rest[:at] + as_flags(load(path), parser, path) + rest[at:]
    return argv
