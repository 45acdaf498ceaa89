"""The credentials of one cluster: a login per role instance, the router's access control, the learner's
signing key pair. `iarl up` makes them in `<run-dir>/secrets/` (mode 0700, every secret file 0600) on first
start and reuses them when the run is resumed, so a resumed learner keeps signing with the key its actors
already trust. `iarl secrets` makes the same folder for a cluster started by other means (compose, hosts).

    secrets/usrpwd.txt        the router's user:password dictionary              (0600)
    secrets/<user>.pw         one service's password, passed as --password-file (0600)
    secrets/acl.json5         the router's access_control section (iarl.wire.acl: default deny, per role)
    secrets/learner.key       the learner's Ed25519 private key, --signing-key     (0600)
    secrets/learner.pub       its public key, every follower's --learner-key

With `--split DIR` (the compose cluster's one-shot `secrets` service, deploy/docker-compose.yml) it also copies
into DIR/<part>/ only what one kind of service needs, so each container mounts its own part and no other:

    router/      usrpwd.txt, acl.json5 (and zenohd.json5 with --zenohd-config: the official router image's config)
    learner/     learner.pw, learner.key
    evaluator/   evaluator.pw, learner.pub
    actors/      actor<k>.pw and expert<k>.pw of every slot k, learner.pub, and slot<k>.lock: a replica claims
                 slot k by holding a lock on slot<k>.lock (deploy/iarl-actor-pair.sh), so every actor replica
                 can read every slot's passwords (deploy/README.md, "The compose cluster", says what that means)
"""

from __future__ import annotations

import argparse
import json
import os
import secrets as pysecrets
import sys
from dataclasses import dataclass
from pathlib import Path

from iarl.wire import acl
from iarl.wire.keys import drone_count, drone_names
from iarl.wire.signing import write_private

# the parts of a split (`--split`), one per kind of compose service
PARTS = ("router", "learner", "evaluator", "actors")


@dataclass(frozen=True)
class ClusterSecrets:
    dir: Path
    identities: tuple[acl.Identity, ...]

    @property
    def usrpwd(self) -> Path:
        return self.dir / "usrpwd.txt"

    @property
    def acl(self) -> Path:
        return self.dir / "acl.json5"

    @property
    def signing_key(self) -> Path:
        return self.dir / "learner.key"

    @property
    def learner_pub(self) -> Path:
        return self.dir / "learner.pub"

    def password_file(self, user: str) -> Path:
        return self.dir / f"{user}.pw"

    def pair_key(self, actor: str) -> Path:
        """The key `actor` shares with its expert service (iarl.wire.pair_key), made on first use."""
        from iarl.wire.pair_key import new_pair_key

        path = self.dir / f"{actor}.pair"
        return path if path.is_file() else new_pair_key(path)

    def login(self, user: str) -> list[str]:
        """The flags that log a service in as `user`."""
        if user not in {i.user for i in self.identities}:
            raise KeyError(f"no identity {user!r} in {self.dir}")
        return ["--user", user, "--password-file", str(self.password_file(user))]

    def password(self, user: str) -> str:
        return self.password_file(user).read_text().strip()


def _read_dictionary(path: Path) -> dict[str, str]:
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            user, pw = line.split(":", 1)
            out[user] = pw
    return out


def ensure_cluster_secrets(
    secrets_dir: str | os.PathLike,
    run: str,
    actors: list[str],
    *,
    depth: bool = False,
    console: str | None = None,
    console_flies: bool = True,
    drones: dict[str, list[str]] | None = None,
) -> ClusterSecrets:
    """Create or complete `secrets_dir` for `run` with these actors; existing passwords and keys are kept.

    `console` / `console_flies`: `iarl up --console`'s pilot console login (iarl.wire.acl.cluster_identities).
    `drones`: the drones of each actor that flies more than one (their keys join its login's rules).
    """
    d = Path(secrets_dir)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)  # nothing in it is anyone else's business
    identities = tuple(
        acl.cluster_identities(
            actors,
            experts=True,
            depth=depth,
            console=console,
            console_flies=console_flies,
            drones={a: d for a, d in (drones or {}).items() if d != [a]},
        )
    )
    s = ClusterSecrets(d, identities)
    users = _read_dictionary(s.usrpwd)
    changed = False
    for ident in identities:
        if ident.user not in users:
            users[ident.user] = pysecrets.token_urlsafe(24)  # 192 bits; no ':' in the urlsafe alphabet
            changed = True
    if changed or not s.usrpwd.is_file():
        write_private(s.usrpwd, "".join(f"{u}:{p}\n" for u, p in sorted(users.items())).encode())
    for ident in identities:
        pw = s.password_file(ident.user)
        if not pw.is_file() or pw.read_text().strip() != users[ident.user]:
            write_private(pw, (users[ident.user] + "\n").encode())
    # the rules follow the identities of this start (an extra actor on resume gets its own)
    write_private(s.acl, json.dumps(acl.cluster_acl(run, identities), indent=1).encode())
    if not s.signing_key.is_file():
        from iarl.wire.signing import generate_keypair

        generate_keypair(s.signing_key, s.learner_pub)
    elif not s.learner_pub.is_file():
        _write_public(s.signing_key, s.learner_pub)
    return s


def _write_public(private_path: Path, public_path: Path) -> None:
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_private_key(private_path.read_bytes(), password=None)
    public_path.write_bytes(
        key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )
    )


def split_for_services(
    s: ClusterSecrets, out: str | os.PathLike, *, zenohd_config: str | os.PathLike | None = None
) -> dict[str, Path]:
    """Copy into `out/<part>/` only what each kind of service needs (module docstring); {part: folder}.

    A file is rewritten only when its content changed and the lock files are never replaced, so running this
    again while a cluster runs (compose re-runs its one-shot service on every `up`) leaves the files, and the
    slot locks the running actor replicas hold, as they are. Files no longer part of a folder are removed.
    """
    out = Path(out)
    actors = [i for i in s.identities if i.role == "actor"]
    experts = {i.actor: i.user for i in s.identities if i.role == "expert"}
    files: dict[str, dict[str, Path]] = {
        "router": {"usrpwd.txt": s.usrpwd, "acl.json5": s.acl},
        "learner": {"learner.pw": s.password_file("learner"), "learner.key": s.signing_key},
        "evaluator": {"evaluator.pw": s.password_file("evaluator"), "learner.pub": s.learner_pub},
        "actors": {"learner.pub": s.learner_pub},
    }
    for a in actors:
        files["actors"][f"{a.user}.pw"] = s.password_file(a.user)
        files["actors"][f"{experts[a.actor]}.pw"] = s.password_file(experts[a.actor])
    made: dict[str, bytes] = {}
    if zenohd_config is not None:
        made["zenohd.json5"] = zenohd_router_config(zenohd_config, s, out / "router" / "usrpwd.txt")
    dirs = {}
    for part in PARTS:
        d = out / part
        d.mkdir(parents=True, exist_ok=True)
        os.chmod(d, 0o700)
        keep = set(files[part])
        contents = {name: src.read_bytes() for name, src in files[part].items()}
        if part == "router":
            contents |= made
            keep |= set(made)
        for name, data in contents.items():
            path = d / name
            if not path.is_file() or path.read_bytes() != data:
                write_private(path, data)
            else:
                os.chmod(path, 0o600)  # e.g. learner.pub, written 0644 in the main folder
        if part == "actors":
            for k in range(len(actors)):
                lock = d / f"slot{k}.lock"
                keep.add(lock.name)
                # created once and never replaced: a replica's lock is on this very inode
                os.close(os.open(lock, os.O_RDONLY | os.O_CREAT, 0o600))
        for stale in d.iterdir():
            if stale.name not in keep:
                stale.unlink()
        dirs[part] = d
    return dirs


def zenohd_router_config(
    base: str | os.PathLike, s: ClusterSecrets, dictionary_file: str | os.PathLike
) -> bytes:
    """The official router image's config: `base` (deploy/zenoh/router.json5) with usrpwd authentication
    (`dictionary_file`, as the router will see it) and this cluster's access rules switched on."""
    import zenoh

    config = zenoh.Config.from_file(str(base))
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(dictionary_file)))
    config.insert_json5("access_control", s.acl.read_text())
    return (str(config) + "\n").encode()


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl secrets", description=__doc__)
    p.add_argument("--run", required=True, help="run name the access rules are written for")
    p.add_argument("--actors", type=int, default=2, help="actors actor0..actor<N-1> (default: 2)")
    p.add_argument("--depth", action="store_true", help="also a depth-<actor> login per actor (MAVSDK)")
    p.add_argument(
        "--envs",
        type=drone_count,
        default=1,
        metavar="K",
        help="drones per actor (`iarl actor --envs K`): each actor login may also key chunks, grants and "
        "telemetry by <actor>-0..<actor>-<K-1>, besides its own name (a real drone's slot flies one; default: 1)",
    )
    p.add_argument("--out", required=True, help="the secrets folder to create or complete")
    p.add_argument(
        "--split",
        metavar="DIR",
        help="also copy into DIR/router, DIR/learner, DIR/evaluator and DIR/actors only what each needs "
        "(the compose cluster's folders, one per kind of service)",
    )
    p.add_argument(
        "--zenohd-config",
        metavar="BASE",
        help="with --split: write DIR/router/zenohd.json5, the config BASE (deploy/zenoh/router.json5) with "
        "these logins and access rules, for the official router image",
    )
    return p


def main(args: argparse.Namespace) -> int:
    if args.zenohd_config and not args.split:
        print("iarl secrets: --zenohd-config needs --split", file=sys.stderr)
        return 2
    try:
        actors = [f"actor{i}" for i in range(args.actors)]
        # a slot may be a replica flying K drones or a real drone flying one: both names are its own
        drones = {a: [a, *drone_names(a, args.envs)] for a in actors} if args.envs > 1 else None
        s = ensure_cluster_secrets(args.out, args.run, actors, depth=args.depth, drones=drones)
        parts = split_for_services(s, args.split, zenohd_config=args.zenohd_config) if args.split else {}
    except OSError as e:
        # typically a compose volume whose root this user does not own (the image makes its mount points)
        print(
            f"iarl secrets: cannot write {e.filename}: {e.strerror} (running as uid {os.getuid()})",
            file=sys.stderr,
        )
        return 2
    print(f"secrets of run {args.run} in {s.dir}: users {', '.join(i.user for i in s.identities)}")
    for part, d in parts.items():
        print(f"  {part}: {d} ({', '.join(sorted(p.name for p in d.iterdir()))})")
    return 0
