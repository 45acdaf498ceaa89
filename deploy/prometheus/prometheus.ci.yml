# Prometheus of the CI compose test only (deploy/docker-compose.ci.yml, scripts/ci_compose.sh): the same jobs and
# rules as prometheus.yml, for host networking on 127.0.0.1, where every service has its own port and the two
# actor replicas hold slots 0 and 1 (iarl-actor-pair.sh: IARL_ACTOR_SLOTS, ports + 10 per slot).
global:
  scrape_interval: 2s
  scrape_timeout: 2s
  evaluation_interval: 5s

rule_files:
  - /etc/prometheus/rules/*.yml

scrape_configs:
  - job_name: iarl-learner
    static_configs:
      - targets: ["127.0.0.1:9100"]

  - job_name: iarl-evaluator
    static_configs:
      - targets: ["127.0.0.1:9101"]

  - job_name: iarl-actor
    static_configs:
      - targets: ["127.0.0.1:9102", "127.0.0.1:9112"]

  - job_name: iarl-expert
    static_configs:
      - targets: ["127.0.0.1:9103", "127.0.0.1:9113"]

  - job_name: iarl-router
    static_configs:
      - targets: ["127.0.0.1:9104"]

  - job_name: prometheus
    static_configs:
      - targets: ["127.0.0.1:9090"]
