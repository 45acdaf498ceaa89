"""Deployment (deploy/): the cluster's credentials and access rules. The compose cluster is secure by default (as
`iarl up`): the one-shot secrets service makes the logins, keys and ACL once per cluster, and each kind of
service mounts only its own part, read-only; the router's config (deploy/zenoh/router.json5) is valid for Zenoh
and its documented access control is what `iarl router` generates; the official router image's config that the
secrets service writes turns logins and deny-by-default rules on (a real Zenoh router refuses an anonymous
session and admits an actor's login).
"""

from __future__ import annotations

import json
import re

import pytest
from cluster_util import free_port
from deploy_util import (
    COMPOSE,
    DOCKERFILE,
    OVERRIDES,
    ROUTER_JSON5,
    SECRETS,
    SLOTS,
    flag,
    iarl_commands,
    interpolate,
    load_compose,
    make_secrets,
    named_mounts,
    yaml,
)


def test_compose_cluster_is_secure_by_default():
    """As `iarl up`: logins, per-role access rules and signed weights unless IARL_INSECURE=1 says otherwise; the
    credentials made per cluster by the one-shot secrets service, each service mounting only its own part."""
    from iarl.cli import build_parser
    from services.secrets import PARTS

    raw = yaml.safe_load(COMPOSE.read_text())
    compose = load_compose()
    services = compose["services"]
    assert "--insecure" not in json.dumps(raw), "no service is insecure by default"
    parser = build_parser()
    # the secrets service: every part, one volume each, under the folder the scripts read; no network
    sec = services["secrets"]
    args = parser.parse_args([str(a) for a in sec["command"]])
    assert args.verb == "secrets" and args.run == flag(
        iarl_commands("learner", services["learner"])[0][1], "--run"
    )
    assert args.actors == SLOTS and args.split == SECRETS and args.out == f"{SECRETS}/all"
    assert sec["network_mode"] == "none" and "networks" not in sec
    sec_mounts = named_mounts(sec, compose)
    assert sec_mounts == {f"{SECRETS}/all": "secrets", **{f"{SECRETS}/{p}": f"secrets-{p}" for p in PARTS}}
    assert not any(str(v).endswith(":ro") for v in sec["volumes"])  # it writes them
    part_of = {"router": "router", "learner": "learner", "evaluator": "evaluator", "actor": "actors"}
    for name, svc in services.items():
        mounts = {t: v for t, v in named_mounts(svc, compose).items() if v.startswith("secrets")}
        if name == "secrets":
            continue
        if name not in part_of:  # Prometheus, Grafana
            assert not mounts, f"{name} mounts credentials"
            continue
        part = part_of[name]
        # its own part, read-only, and nothing else (the master volume only in the secrets service)
        assert mounts == {f"{SECRETS}/{part}": f"secrets-{part}"}, (name, mounts)
        assert f"secrets-{part}:{SECRETS}/{part}:ro" in svc["volumes"], name
        assert svc["environment"]["IARL_INSECURE"] == "0", f"{name}: secure unless IARL_INSECURE=1"
        assert svc["depends_on"]["secrets"]["condition"] == "service_completed_successfully", name
        for role, argv in iarl_commands(name, svc):
            # every credential it is given lies in its own part
            paths = [a for a in argv if a.startswith(SECRETS + "/")]
            assert paths and all(p.startswith(f"{SECRETS}/{part}/") for p in paths), (name, role, paths)
            args = parser.parse_args(argv)
            if role in ("learner", "evaluator", "actor", "expert"):
                assert args.user and args.password_file and args.password is None, (name, role)
            if role == "learner":
                assert args.signing_key
            if role in ("evaluator", "actor"):
                assert args.learner_key, f"{name} ({role}) must load only signed weights"
    assert "IARL_INSECURE" in raw["services"]["router"]["environment"]
    assert raw["x-iarl"]["environment"]["IARL_INSECURE"] == "${IARL_INSECURE:-0}"
    # the image makes the mount points, owned by the services' user, so a new volume is theirs and 0700
    text = DOCKERFILE.read_text()
    for part in ("all", *PARTS):
        assert f"{SECRETS}/{part}" in text
    assert "chown -R 10001:10001 /secrets" in text and "chmod 0700 /secrets/all" in text
    # the official router image's override: the same logins and rules, from the config the secrets service makes
    zenohd = yaml.safe_load(re.sub(r"!reset\b", "", OVERRIDES["zenohd"].read_text()))["services"]
    assert zenohd["router"]["command"] == ["-c", f"{SECRETS}/router/zenohd.json5"]
    zsec = parser.parse_args([str(a) for a in interpolate(zenohd["secrets"]["command"], {})])
    assert zsec.split == SECRETS and zsec.zenohd_config == "/etc/zenoh/router.json5"
    assert "./zenoh/router.json5:/etc/zenoh/router.json5:ro" in zenohd["secrets"]["volumes"]


def test_router_config_is_valid_for_zenoh_and_matches_the_python_clients():
    import zenoh

    from iarl.wire import session as wire

    config = zenoh.Config.from_file(str(ROUTER_JSON5))  # the same config crate as zenohd 1.10.2
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("transport/link/rx/max_message_size")) == wire.DEFAULT_MAX_MESSAGE_BYTES
    rest = json.loads(config.get_json("plugins/rest/http_port"))
    assert rest.startswith("127.0.0.1:"), "the REST plugin must stay on the container's loopback"
    # the commented-out access control is what `iarl router --learner-user learner` generates
    text = ROUTER_JSON5.read_text()
    block = re.search(r"^  // access_control: \{\n(.*?)^  // \},\n", text, re.M | re.S)
    assert block, "router.json5 documents an access_control section"
    acl_text = "{" + "\n".join(ln.split("//", 1)[1] for ln in block.group(1).splitlines()) + "}"
    config.insert_json5("access_control", acl_text)
    acl = json.loads(config.get_json("access_control"))
    users = acl["subjects"][0]["usernames"] + ["learner"]
    generated = zenoh.Config()  # normalised by the same parser, which fills in the optional fields
    generated.insert_json5("access_control", json.dumps(wire.learner_only_weights_acl(["learner"], users)))
    assert acl == json.loads(generated.get_json("access_control"))
    auth = re.search(r"^    // auth: \{\n(.*?)^    // \},\n", text, re.M | re.S)
    assert auth and "dictionary_file" in auth.group(1)


def test_secrets_service_gives_each_kind_of_service_only_its_own_part(tmp_path):
    import stat

    from services.secrets import PARTS

    root = tmp_path / "secrets"
    s = make_secrets(root, slots=3, zenohd=True)
    parts = {p: sorted(f.name for f in (root / p).iterdir()) for p in PARTS}
    assert parts == {
        "router": ["acl.json5", "usrpwd.txt", "zenohd.json5"],
        "learner": ["learner.key", "learner.pw"],
        "evaluator": ["evaluator.pw", "learner.pub"],
        "actors": sorted(
            ["learner.pub"] + [f"{r}{k}.pw" for r in ("actor", "expert") for k in range(3)]
            + [f"slot{k}.lock" for k in range(3)]
        ),
    }  # fmt: skip
    for d in [root / "all", *(root / p for p in PARTS)]:
        assert stat.S_IMODE(d.stat().st_mode) == 0o700, d
        for f in d.iterdir():
            if f.name != "learner.pub" or d.name != "all":
                assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    for p in PARTS:
        for f in (root / p).iterdir():
            if f.suffix in (".pw", ".key", ".pub"):
                assert f.read_bytes() == (s.dir / f.name).read_bytes(), f
    # a second run (compose runs the one-shot service on every `up`) keeps passwords, keys and the locks' inodes
    before = {f: (f.stat().st_ino, f.read_bytes()) for p in PARTS for f in (root / p).iterdir()}
    make_secrets(root, slots=3, zenohd=True)
    assert {f: (f.stat().st_ino, f.read_bytes()) for f in before} == before

    # the official router image's config: the logins and the access rules on, the rest as router.json5
    import zenoh

    from iarl.wire import session as wire

    config = zenoh.Config.from_file(str(root / "router" / "zenohd.json5"))
    assert json.loads(config.get_json("access_control/enabled")) is True
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == f"{root}/router/usrpwd.txt"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    port = free_port()
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    router = zenoh.open(config)
    try:
        ep = f"tcp/127.0.0.1:{port}"
        with pytest.raises(wire.SessionError):
            wire.open_session("client", [ep], connect_timeout_s=2.0)  # anonymous
        actor = wire.open_session(
            "client", [ep], connect_timeout_s=5.0, user="actor2", password=s.password("actor2")
        )
        actor.close()
    finally:
        router.close()
