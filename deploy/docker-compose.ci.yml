# The CI compose test's override (scripts/ci_compose.sh), on top of docker-compose.yml:
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.ci.yml up -d --no-build --scale actor=2
#
# It changes only what the CI machine forces, nothing the cluster does:
# - host networking on 127.0.0.1 (no container network may be used there): every service binds loopback and
#   finds the others through extra_hosts; the actor replicas serve their metrics on their login slot's ports
#   (IARL_ACTOR_SLOT_STRIDE, see iarl-actor-pair.sh) since they share the host's ports and name;
# - local images only: the iarl image built by the script, and a STAND-IN for prom/prometheus built from
#   Debian's prometheus package (scripts/build_base_images.sh), with prometheus.ci.yml (the same jobs and rules
#   for loopback); Grafana has no Debian or PyPI build, so it is left out here (profile `grafana`) and checked
#   statically by tests/test_deploy_monitoring.py;
# - the sizes come from the compose file's own variables (the script sets the smoke budget).
x-loopback-hosts: &loopback-hosts
  - "router:127.0.0.1"
  - "learner:127.0.0.1"
  - "evaluator:127.0.0.1"
  - "prometheus:127.0.0.1"

services:
  secrets:
    # no network at all (network_mode: none in docker-compose.yml); the local image only
    pull_policy: never

  router:
    network_mode: host
    networks: !reset []
    ports: !reset []
    extra_hosts: *loopback-hosts
    pull_policy: never
    # the compose file's own router command, listening on loopback (scripts/ci_compose.sh sets IARL_ROUTER_LISTEN)

  learner:
    network_mode: host
    networks: !reset []
    extra_hosts: *loopback-hosts
    pull_policy: never

  actor:
    network_mode: host
    networks: !reset []
    extra_hosts: *loopback-hosts
    pull_policy: never
    environment:
      IARL_ACTOR_SLOT_STRIDE: "10"

  evaluator:
    network_mode: host
    networks: !reset []
    extra_hosts: *loopback-hosts
    pull_policy: never

  prometheus:
    # STAND-IN: Debian's prometheus package in place of the prom/prometheus image, same flags and paths
    image: ${IARL_PROMETHEUS_STANDIN_IMAGE:-iarl-prometheus-standin:bookworm}
    entrypoint: ["prometheus"]
    network_mode: host
    networks: !reset []
    ports: !reset []
    extra_hosts: *loopback-hosts
    pull_policy: never
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=1h
      - --web.listen-address=127.0.0.1:9090
    volumes: !override
      - ./prometheus/prometheus.ci.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus/rules:/etc/prometheus/rules:ro
      - prometheus-data:/prometheus

  grafana:
    profiles: [grafana]
    network_mode: host
    networks: !reset []
    ports: !reset []

# no container network at all: compose must not create the bridge network `iarl` (a 172.x address on the host)
networks: !reset {}
