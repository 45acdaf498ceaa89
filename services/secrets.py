"""The credentials of one cluster: a login per role instance, the router's access control, the learner's
signing key pair. `iarl up` makes them in `<run-dir>/secrets/` (mode 0700, every secret file 0600) on first
start and reuses them when the run is resumed, so a resumed learner keeps signing with the key its actors
already trust. `iarl secrets` makes the same folder for a cluster started by other means (compose, hosts).

    secrets/usrpwd.txt        the router's user:password dictionary              (0600)
    secrets/<user>.pw         one service's password, passed as --password-file (0600)
    secrets/acl.json5         the router's access_control section (iarl.wire.acl: default deny, per role)
    secrets/learner.key       the learner's Ed25519 private key, --signing-key     (0600)
    secrets/learner.pub       its public key, every follower's --learner-key
"""

from __future__ import annotations

import argparse
import json
import os
import secrets as pysecrets
from dataclasses import dataclass
from pathlib import Path

from iarl.wire import acl
from iarl.wire.signing import write_private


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
    secrets_dir: str | os.PathLike, run: str, actors: list[str], *, depth: bool = False
) -> ClusterSecrets:
    """Create or complete `secrets_dir` for `run` with these actors; existing passwords and keys are kept."""
    d = Path(secrets_dir)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)  # nothing in it is anyone else's business
    identities = tuple(acl.cluster_identities(actors, experts=True, depth=depth))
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


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="iarl secrets", description=__doc__)
    p.add_argument("--run", required=True, help="run name the access rules are written for")
    p.add_argument("--actors", type=int, default=2, help="actors actor0..actor<N-1> (default: 2)")
    p.add_argument("--depth", action="store_true", help="also a depth-<actor> login per actor (MAVSDK)")
    p.add_argument("--out", required=True, help="the secrets folder to create or complete")
    return p


def main(args: argparse.Namespace) -> int:
    s = ensure_cluster_secrets(
        args.out, args.run, [f"actor{i}" for i in range(args.actors)], depth=args.depth
    )
    print(f"secrets of run {args.run} in {s.dir}: users {', '.join(i.user for i in s.identities)}")
    return 0
