# Prometheus for the compose cluster: scrapes every iarl service by its compose service name and the
# --metrics-port in its command (deploy/docker-compose.yml). The actor service scales (`--scale actor=N`):
# the name `actor` resolves to one A record per replica on the compose network, so DNS service discovery
# finds every replica, each with its actor (9102) and its expert (9103) in the same container. The router is
# `iarl router --metrics-port 9104` from the iarl image.
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 15s

# alert rules (deploy/README.md, "Alerts"; unit tests in deploy/prometheus/tests/): deploy/prometheus/rules/,
# mounted here
rule_files:
  - /etc/prometheus/rules/*.yml

scrape_configs:
  - job_name: iarl-learner
    static_configs:
      - targets: ["learner:9100"]

  - job_name: iarl-evaluator
    static_configs:
      - targets: ["evaluator:9101"]

  - job_name: iarl-actor
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9102
        refresh_interval: 10s

  - job_name: iarl-expert
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9103
        refresh_interval: 10s

  - job_name: iarl-router
    static_configs:
      - targets: ["router:9104"]

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
