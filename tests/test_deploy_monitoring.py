"""Deployment (deploy/): monitoring, read statically. Prometheus scrapes every metrics port of the compose
services by service name (one A record per scaled replica), Grafana's provisioning points at Prometheus and the
dashboard, promtool (where installed) accepts the configs and the alert rules, and the alert rules and the CI
Prometheus config agree with the deploy config and name only metrics and jobs that exist.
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
    PROMETHEUS_CI_YML,
    PROMETHEUS_YML,
    RULES,
    dashboard_metric_names,
    iarl_services,
    load_compose,
    metrics_ports,
    yaml,
)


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
    uid = sources[0]["uid"]
    panels = [p for p in dash["panels"] if p["type"] != "row"]
    assert panels
    for p in panels:
        assert p["datasource"]["uid"] == uid, f"panel {p['title']}: data source"
        assert p["targets"] and all(t["expr"] for t in p["targets"]), f"panel {p['title']}: no query"
    names = dashboard_metric_names()
    for wanted in (
        "iarl_eval_r_nt", "iarl_eval_r_iat", "iarl_eval_ir", "iarl_eval_collision_rate", "iarl_actor_frames_per_second",
        "iarl_learner_policy_loss", "iarl_learner_value_loss", "iarl_learner_imitation_loss", "iarl_learner_kl",
        "iarl_learner_beta", "iarl_learner_policy_lag", "iarl_learner_queue_depth", "iarl_rejected_total",
    ):  # fmt: skip
        assert wanted in names, f"the dashboard lacks {wanted}"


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


def test_alert_rules_and_the_ci_prometheus_config_match_the_deploy_config():
    main, ci = (yaml.safe_load(p.read_text()) for p in (PROMETHEUS_YML, PROMETHEUS_CI_YML))
    assert main["rule_files"] == ci["rule_files"] == ["/etc/prometheus/rules/*.yml"]
    assert [j["job_name"] for j in main["scrape_configs"]] == [j["job_name"] for j in ci["scrape_configs"]]
    compose = load_compose()
    mounts = compose["services"]["prometheus"]["volumes"]
    assert "./prometheus/rules:/etc/prometheus/rules:ro" in mounts
    alerts = {
        r["alert"]: r
        for f in RULES.glob("*.yml")
        for g in yaml.safe_load(f.read_text())["groups"]
        for r in g["rules"]
    }
    assert {
        "IarlLearnerStalled",
        "IarlActorDown",
        "IarlInterventionRateRising",
        "IarlRejectionsRising",
    } <= set(alerts)
    jobs = {j["job_name"] for j in main["scrape_configs"]}
    for name, rule in alerts.items():  # every metric and job a rule names exists
        for metric in re.findall(r"\biarl_[a-z0-9_]+", rule["expr"]):
            assert metric in dashboard_metric_names() | {"iarl_learner_version"}, f"{name}: {metric}"
        for job in re.findall(r'job=~?"([^"]+)"', rule["expr"]):
            assert set(job.split("|")) <= jobs, f"{name}: job {job}"
