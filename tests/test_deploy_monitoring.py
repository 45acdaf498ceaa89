"""Deployment (deploy/): monitoring, read statically. Prometheus scrapes every metrics port of the compose
services by service name (one A record per scaled replica), Grafana's provisioning points at Prometheus and the
dashboard, whose data source is a variable and whose every panel axis has one unit; promtool (where installed)
accepts the configs and the alert rules and passes their unit tests (each alert firing and not firing, a finished
run firing nothing); the alert rules and the CI Prometheus config agree with the deploy config; every metric a
panel or a rule names is defined in iarl/ or services/; deploy/README.md says what to do for every alert.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import urllib.parse

import pytest
from deploy_util import (
    DASHBOARD,
    DASHBOARD_PROVIDERS,
    DATASOURCES,
    DEPLOY,
    PROMETHEUS_CI_YML,
    PROMETHEUS_YML,
    ROOT,
    RULES,
    alert_rules,
    code_metric_names,
    dashboard_metric_names,
    iarl_services,
    load_compose,
    mavsdk_only_metric_names,
    metrics_ports,
    yaml,
)

RULE_TESTS = DEPLOY / "prometheus" / "tests" / "iarl_test.yml"
# series that are no iarl metric: Prometheus' own per target, and prometheus_client's process collector (Linux)
STANDARD_SERIES = {"up", "process_start_time_seconds"}


def test_prometheus_scrapes_every_metrics_port_by_service_name():
    compose = load_compose()
    services = compose["services"]
    config = yaml.safe_load(PROMETHEUS_YML.read_text())
    scraped: set[tuple[str, int]] = set()
    for job in config["scrape_configs"]:
        targets = [t for sc in job.get("static_configs", []) for t in sc["targets"]]
        for host_port in targets:
            host, port = host_port.rsplit(":", 1)
            scraped.add((host, int(port)))
        for sd in job.get("dns_sd_configs", []):
            assert sd["type"] == "A", "one A record per scaled replica"
            for host in sd["names"]:
                scraped.add((host, int(sd["port"])))
        assert targets or job.get("dns_sd_configs"), f"job {job['job_name']} scrapes nothing"
    wanted = {(n, p) for n, s in iarl_services(compose).items() for p in metrics_ports(n, s)}
    wanted.add(("localhost", 9090))  # Prometheus itself
    assert scraped == wanted, f"scraped {sorted(scraped)}, exported {sorted(wanted)}"
    # Prometheus listens where Grafana's data source points
    assert "--web.listen-address=0.0.0.0:9090" in services["prometheus"]["command"]
    assert any(v.endswith(":/etc/prometheus/prometheus.yml:ro") for v in services["prometheus"]["volumes"])


def test_grafana_provisioning_points_at_prometheus_and_the_dashboard():
    compose = load_compose()
    grafana = compose["services"]["grafana"]
    mounts = {str(v).split(":")[0]: str(v).split(":")[1] for v in grafana["volumes"]}
    assert mounts["./grafana/provisioning"] == "/etc/grafana/provisioning"
    sources = [
        d for f in sorted(DATASOURCES.glob("*.yml")) for d in yaml.safe_load(f.read_text())["datasources"]
    ]
    assert len(sources) == 1 and sources[0]["type"] == "prometheus"
    url = urllib.parse.urlsplit(sources[0]["url"])
    assert url.hostname == "prometheus" and url.port == 9090
    providers = [
        p
        for f in sorted(DASHBOARD_PROVIDERS.glob("*.yml"))
        for p in yaml.safe_load(f.read_text())["providers"]
    ]
    assert [p["options"]["path"] for p in providers] == [mounts["./grafana/dashboards"]]
    dash = json.loads(DASHBOARD.read_text())
    panels = [p for p in dash["panels"] if p["type"] != "row"]
    assert panels
    for p in panels:
        assert p["targets"] and all(t["expr"] for t in p["targets"]), f"panel {p['title']}: no query"
    # the provisioned data source is the default one, which the dashboard's DS_PROMETHEUS variable selects
    assert sources[0]["isDefault"] is True
    assert f'"uid": "{sources[0]["uid"]}"' not in DASHBOARD.read_text(), "the dashboard names the uid"
    names = dashboard_metric_names()
    for wanted in (
        "iarl_eval_r_nt", "iarl_eval_r_iat", "iarl_eval_intervention_ratio", "iarl_eval_collision_ratio", "iarl_actor_frames_total",
        "iarl_learner_policy_loss", "iarl_learner_value_loss", "iarl_learner_imitation_loss", "iarl_learner_kl",
        "iarl_learner_beta", "iarl_learner_policy_lag", "iarl_learner_queue_depth", "iarl_rejected_total",
    ):  # fmt: skip
        assert wanted in names, f"the dashboard lacks {wanted}"


def test_dashboard_takes_its_data_source_from_a_variable():
    """No hard-coded data source uid: every panel, query and variable names `${DS_PROMETHEUS}`, a variable of type
    datasource (Prometheus), which `__inputs` declares for Grafana's import."""
    dash = json.loads(DASHBOARD.read_text())
    (inp,) = dash["__inputs"]
    assert inp == {**inp, "name": "DS_PROMETHEUS", "type": "datasource", "pluginId": "prometheus"}
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    assert variables["DS_PROMETHEUS"]["type"] == "datasource"
    assert variables["DS_PROMETHEUS"]["query"] == "prometheus"
    want = {"type": "prometheus", "uid": "${DS_PROMETHEUS}"}
    for v in dash["templating"]["list"]:
        if v["type"] == "query":
            assert v["datasource"] == want, f"variable {v['name']}"
    for p in dash["panels"]:
        if p["type"] == "row":
            continue
        assert p["datasource"] == want, f"panel {p['title']}"
        for t in p["targets"]:
            assert t["datasource"] == want, f"panel {p['title']} query {t['refId']}"

    def uids(node):
        if isinstance(node, dict):
            if "uid" in node and isinstance(node.get("type"), str) and node["type"] == "prometheus":
                yield node["uid"]
            for v in node.values():
                yield from uids(v)
        elif isinstance(node, list):
            for v in node:
                yield from uids(v)

    assert set(uids(dash)) == {"${DS_PROMETHEUS}"}


def _legend_matches(options: str, matcher: str, legend: str) -> bool:
    shown = re.sub(r"\{\{\s*(\w+)\s*\}\}", r"\1", legend)  # {{actor}} shows as a value: any word here
    if matcher == "byName":
        return options == legend
    assert matcher == "byRegexp", matcher
    return re.fullmatch(options, shown) is not None or re.fullmatch(options, legend) is not None


def series_axes(panel: dict) -> list[tuple[str, str, str, str]]:
    """(legend, expr, unit, axis side) of every query of a time series panel, after its field overrides."""
    defaults = panel["fieldConfig"]["defaults"]
    out = []
    for t in panel["targets"]:
        unit = defaults.get("unit", "short")
        side = defaults.get("custom", {}).get("axisPlacement", "auto")
        for o in panel["fieldConfig"].get("overrides", []):
            if _legend_matches(o["matcher"]["options"], o["matcher"]["id"], t["legendFormat"]):
                props = {pr["id"]: pr["value"] for pr in o["properties"]}
                unit = props.get("unit", unit)
                side = props.get("custom.axisPlacement", side)
        out.append((t["legendFormat"], t["expr"], unit, "left" if side == "auto" else side))
    return out


def test_dashboard_units_and_axes():
    """Each axis of a panel carries one unit; shares (a rate over a rate, "share" series; not a "/s" one) are 0-1 percentunit,
    seconds are `s`; the update throughput panel draws samples/s alone (no sigma, no 0-1 share on its axis)."""
    dash = json.loads(DASHBOARD.read_text())
    series = [p for p in dash["panels"] if p["type"] == "timeseries"]
    assert series
    for p in series:
        axes = series_axes(p)
        by_side: dict[str, set[str]] = {}
        for legend, expr, unit, side in axes:
            by_side.setdefault(side, set()).add(unit)
            # a rate over a rate is a share unless it is "per second" (the update's samples over its seconds)
            if (" / " in expr and not legend.endswith("/s")) or "share" in legend:
                assert unit == "percentunit", f"{p['title']}: {legend!r} is a share, drawn in {unit}"
            if re.fullmatch(r"iarl_\w+_seconds(\{[^}]*\})?", expr) or "_seconds_bucket" in expr:
                assert unit == "s", f"{p['title']}: {legend!r} is in seconds, drawn in {unit}"
        for side, units in by_side.items():
            assert len(units) == 1, f"{p['title']}: the {side} axis mixes units {sorted(units)}"
        for o in p["fieldConfig"].get("overrides", []):  # an override that matches no series is a typo
            assert any(
                _legend_matches(o["matcher"]["options"], o["matcher"]["id"], t["legendFormat"])
                for t in p["targets"]
            ), f"{p['title']}: override {o['matcher']} matches no series"
    (update,) = [p for p in series if p["title"] == "Update throughput"]
    assert [e for _l, e, _u, _s in series_axes(update)] == [
        "rate(iarl_learner_samples_trained_total[5m]) / rate(iarl_learner_update_seconds_total[5m])"
    ]
    assert update["fieldConfig"]["defaults"]["custom"]["axisLabel"] == "samples/s"
    sigma = [p["title"] for p in series if any("iarl_learner_sigma" in t["expr"] for t in p["targets"])]
    assert sigma == ["Policy sigma"], sigma


def test_dashboard_rows_for_training_safety_and_real_drones():
    dash = json.loads(DASHBOARD.read_text())
    rows: dict[str, list[dict]] = {}
    current = None
    for p in sorted(dash["panels"], key=lambda p: (p["gridPos"]["y"], p["gridPos"]["x"])):
        if p["type"] == "row":
            current = p["title"]
            rows[current] = []
        else:
            assert current is not None, f"panel {p['title']} before any row"
            rows[current].append(p)

    def exprs(row: str) -> str:
        return " ".join(t["expr"] for p in rows[row] for t in p["targets"])

    (safety,) = [r for r in rows if r.startswith("Training safety")]
    assert 'iarl_learner_training_episodes_total{outcome="collision"}' in exprs(safety)
    assert "sum by (outcome) (rate(iarl_learner_training_episodes_total" in exprs(safety)
    assert "iarl_expert_interventions_total" in exprs(safety)
    (drones,) = [r for r in rows if r.startswith("Real drones")]
    for metric in (
        "iarl_actor_spool_chunks", "iarl_actor_holds_total", "iarl_actor_depth_age_seconds",
        "iarl_actor_chunks_resent_total", "iarl_actor_chunks_acked_total", 'reason="link"',
    ):  # fmt: skip
        assert metric in exprs(drones), f"the real drones row lacks {metric}"
    # the drones' row shows what only the MAVSDK actor defines, and every one of those metrics
    assert mavsdk_only_metric_names() <= set(re.findall(r"\biarl_[a-z0-9_]+", exprs(drones)))
    # panels do not overlap
    cells = set()
    for p in dash["panels"]:
        g = p["gridPos"]
        for y in range(g["y"], g["y"] + g["h"]):
            for x in range(g["x"], g["x"] + g["w"]):
                assert (x, y) not in cells, f"panel {p['title']} overlaps another at {(x, y)}"
                cells.add((x, y))


def test_every_dashboard_and_alert_metric_is_defined_in_the_code():
    """A static check, no cluster needed: every iarl_* series a panel or an alert rule queries is one that a
    counter, gauge or histogram of iarl/ or services/ exports (tests/test_deploy_live.py checks the live
    endpoints too)."""
    defined = code_metric_names()
    assert "iarl_learner_training_episodes_total" in defined and "iarl_actor_spool_chunks" in defined
    missing = sorted(dashboard_metric_names() - defined)
    assert not missing, f"the dashboard queries metrics no code defines: {missing}"
    for name, rule in alert_rules().items():
        named = set(re.findall(r"\b[a-z_][a-z0-9_]*(?=\s*[{\[])|\biarl_[a-z0-9_]+", rule["expr"]))
        metrics = {
            n for n in named if n.startswith("iarl_") or n in STANDARD_SERIES or n.endswith("_seconds")
        }
        unknown = sorted(metrics - defined - STANDARD_SERIES)
        assert not unknown, f"{name} names metrics no code defines: {unknown}"
    # the static reader misses nothing the metric factories register (read back from prometheus_client)
    from prometheus_client import REGISTRY

    from services.actor.mavsdk_backend import mavsdk_metrics
    from services.learner.learner_metrics import LearnerMetrics

    LearnerMetrics.create()
    mavsdk_metrics("deploy-test")
    suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count")}
    registered = {
        fam.name + s
        for fam in REGISTRY.collect()
        if fam.name.startswith("iarl_")
        for s in suffixes.get(fam.type, ("",))
    }
    assert registered and not registered - defined, sorted(registered - defined)


def test_prometheus_config_passes_promtool():
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip(
            "promtool (Debian package prometheus) is not installed: scripts/ci_prometheus.sh installs it"
        )
    for config in (PROMETHEUS_YML, PROMETHEUS_CI_YML):
        r = subprocess.run(
            [promtool, "check", "config", str(config)], capture_output=True, text=True, timeout=30
        )
        assert r.returncode == 0, r.stdout + r.stderr
    rules = sorted(RULES.glob("*.yml"))
    r = subprocess.run(
        [promtool, "check", "rules", *map(str, rules)], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_alert_rules_pass_their_unit_tests():
    """`promtool test rules`: every alert fires in its case and stays silent in the other, and a run that finishes
    (the learner exits 0 and stays down, actors and evaluator idle) fires nothing."""
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip(
            "promtool (Debian package prometheus) is not installed: scripts/ci_prometheus.sh installs it"
        )
    r = subprocess.run(
        [promtool, "test", "rules", str(RULE_TESTS)], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert r.returncode == 0 and "SUCCESS" in r.stdout + r.stderr, r.stdout + r.stderr


def test_every_alert_has_a_firing_and_a_silent_test_and_the_finished_run_covers_all():
    tests = yaml.safe_load(RULE_TESTS.read_text())
    assert tests["rule_files"] == ["../rules/iarl.yml"] and len(list(RULES.glob("*.yml"))) == 1
    alerts = set(alert_rules())
    fires: set[str] = set()
    silent: set[str] = set()
    for case in tests["tests"]:
        for check in case.get("alert_rule_test", []):
            (fires if check["exp_alerts"] else silent).add(check["alertname"])
    assert fires == alerts and silent == alerts, (sorted(alerts - fires), sorted(alerts - silent))
    finished = tests["tests"][0]
    assert finished["name"] == "a finished run fires nothing"
    learner_up = next(s for s in finished["input_series"] if s["series"].startswith('up{job="iarl-learner"'))
    assert learner_up["values"].startswith("1x") and " 0x" in learner_up["values"], "the learner exits"
    times = {c["eval_time"] for c in finished["alert_rule_test"]}
    assert len(times) >= 3
    for t in times:
        checked = {c["alertname"] for c in finished["alert_rule_test"] if c["eval_time"] == t}
        assert checked == alerts, f"the finished run at {t} does not check {sorted(alerts - checked)}"
    assert all(c["exp_alerts"] == [] for c in finished["alert_rule_test"])


def test_readme_says_what_to_do_for_every_alert():
    text = (DEPLOY / "README.md").read_text()
    section = text.split("\n## Alerts\n", 1)[1].split("\n## ", 1)[0]
    rows = {
        m.group(1): m.group(2) for m in re.finditer(r"^\| `(Iarl\w+)`[^|]*\|([^\n]*)\|\s*$", section, re.M)
    }
    assert set(rows) == set(alert_rules()), sorted(set(rows) ^ set(alert_rules()))
    for name, rest in rows.items():
        fires_when, what_to_do = rest.rsplit("|", 1)
        assert fires_when.strip() and len(what_to_do.strip()) > 20, f"{name}: no action in deploy/README.md"


def test_alert_rules_and_the_ci_prometheus_config_match_the_deploy_config():
    main, ci = (yaml.safe_load(p.read_text()) for p in (PROMETHEUS_YML, PROMETHEUS_CI_YML))
    assert main["rule_files"] == ci["rule_files"] == ["/etc/prometheus/rules/*.yml"]
    assert [j["job_name"] for j in main["scrape_configs"]] == [j["job_name"] for j in ci["scrape_configs"]]
    compose = load_compose()
    mounts = compose["services"]["prometheus"]["volumes"]
    assert "./prometheus/rules:/etc/prometheus/rules:ro" in mounts
    alerts = alert_rules()
    assert {
        "IarlLearnerStalled", "IarlLearnerRestarting", "IarlCheckpointFailed", "IarlPolicyLagHigh",
        "IarlActorStalled", "IarlActorGone", "IarlDroneSpoolGrowing", "IarlInterventionRateRising",
        "IarlRejectionsRising", "IarlTargetDown",
    } <= set(alerts)  # fmt: skip
    jobs = {j["job_name"] for j in main["scrape_configs"]}
    for (
        name,
        rule,
    ) in alerts.items():  # every job a rule names exists; every rule says how bad and what it means
        for job in re.findall(r'job=~?"([^"]+)"', rule["expr"]):
            assert set(job.split("|")) <= jobs, f"{name}: job {job}"
        assert rule["labels"]["severity"] in ("warning", "critical"), name
        assert rule["annotations"]["summary"] and rule["annotations"]["description"], name
    # a finished run's learner is down for good: no rule may alert on its target being down unless it also
    # asks whether the run was done (iarl_learner_done; promtool's finished-run case checks that it holds)
    for name, rule in alerts.items():
        if re.search(r'up\{job=~?"[^"]*iarl-learner[^"]*"\}\s*==\s*0', rule["expr"]):
            assert "unless" in rule["expr"] and "iarl_learner_done" in rule["expr"], name
