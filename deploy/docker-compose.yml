# The IARL training cluster: Zenoh router + learner + N simulated actors (each with its own expert) +
# evaluator + Prometheus + Grafana. From the repository root:
#
#   docker compose -f deploy/docker-compose.yml up -d --build --scale actor=4
#
# Grafana http://127.0.0.1:3000 (dashboard "IARL training"), Prometheus http://127.0.0.1:9090.
# Every size is an environment variable with the paper's value as default (IARL_ITERATION_FRAMES=10000, ...);
# see deploy/README.md. The services run the same `iarl` verbs as `iarl up`; tests/test_deploy.py runs these
# very commands as local processes.
name: iarl

x-iarl: &iarl
  image: ${IARL_IMAGE:-iarl:0.1.0}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    args:
      TORCH_INDEX_URL: ${IARL_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
  restart: on-failure
  init: true
  depends_on:
    router:
      condition: service_started
  environment: &iarl-env
    IARL_LOG: ${IARL_LOG:-INFO}
    OMP_NUM_THREADS: "1"
  stop_grace_period: 30s
  networks: [iarl]

services:
  router:
    # the official router image, pinned to the eclipse-zenoh Python binding of constraints.txt
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    restart: unless-stopped
    init: true
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      # for an actor outside this compose network (a real drone's companion computer, `iarl up` elsewhere):
      # loopback of the host only by default; see deploy/README.md before publishing it wider
      - "127.0.0.1:${IARL_ROUTER_HOST_PORT:-7447}:7447"
    environment:
      RUST_LOG: ${IARL_ROUTER_LOG:-info}
    healthcheck:
      # the admin space, over the REST plugin that router.json5 binds to the container's loopback
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 10s
    networks: [iarl]

  learner:
    <<: *iarl
    command:
      - learner
      - --algo
      - ${IARL_ALGO:-iarl}
      - --preset
      - ${IARL_PRESET:-paper}
      - --iteration-frames
      - ${IARL_ITERATION_FRAMES:-10000}
      - --epochs
      - ${IARL_EPOCHS:-20}
      - --total-frames
      - ${IARL_TOTAL_FRAMES:-1000000}
      - --seq-mode
      - ${IARL_SEQ_MODE:-chunk}
      - --device
      - ${IARL_DEVICE:-cpu}
      - --threads
      - ${IARL_LEARNER_THREADS:-2}
      - --seed
      - ${IARL_SEED:-0}
      # checkpoints (weights, optimizer, beta, version, counters) on the named volume: a restarted learner resumes
      - --run-dir
      - /data/runs/${IARL_RUN:-iarl}
      - --run
      - ${IARL_RUN:-iarl}
      - --connect
      - tcp/router:7447
      - --connect-timeout
      - "60"
      - --metrics-port
      - "9100"
    volumes:
      - runs:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9100/metrics', timeout=3)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s

  actor:
    # one simulated drone + its own expert per replica, both named after the container's hostname
    # (deploy/iarl-actor-pair.sh): `docker compose up --scale actor=N`
    <<: *iarl
    entrypoint: ["iarl-actor-pair"]
    command:
      # the expert: iarl expert serve ... (gated for iarl/iarl-noim, always for sl, never for dagger)
      - expert
      - serve
      - --expert-mode
      - ${IARL_EXPERT_MODE:-gated}
      - --run
      - ${IARL_RUN:-iarl}
      - --connect
      - tcp/router:7447
      - --connect-timeout
      - "60"
      - --metrics-port
      - "9103"
      - --
      # the actor: iarl actor ...
      - actor
      - --algo
      - ${IARL_ALGO:-iarl}
      - --seq-mode
      - ${IARL_SEQ_MODE:-chunk}
      - --run
      - ${IARL_RUN:-iarl}
      - --connect
      - tcp/router:7447
      - --connect-timeout
      - "60"
      - --weights-wait
      - "300"
      - --metrics-port
      - "9102"
    environment:
      <<: *iarl-env
      # the actor's and its expert's name; empty: the container's hostname (one per replica)
      IARL_ACTOR_NAME: ${IARL_ACTOR_NAME:-}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request as u; [u.urlopen(f'http://127.0.0.1:{p}/metrics', timeout=3) for p in (9102, 9103)]"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s

  evaluator:
    <<: *iarl
    command:
      - evaluator
      - --out
      - /data/runs/${IARL_RUN:-iarl}/eval.jsonl
      - --scenes
      - ${IARL_EVAL_SCENES:-10}
      - --every
      - ${IARL_EVAL_EVERY:-1}
      - --seq-mode
      - ${IARL_SEQ_MODE:-chunk}
      - --seed
      - ${IARL_SEED:-0}
      - --run
      - ${IARL_RUN:-iarl}
      - --connect
      - tcp/router:7447
      - --connect-timeout
      - "60"
      - --weights-wait
      - "300"
      - --metrics-port
      - "9101"
    volumes:
      - runs:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9101/metrics', timeout=3)"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s

  prometheus:
    image: prom/prometheus:v2.53.1
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=${IARL_PROMETHEUS_RETENTION:-15d}
      - --web.listen-address=0.0.0.0:9090
    restart: unless-stopped
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:${IARL_PROMETHEUS_HOST_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/healthy"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 15s
    networks: [iarl]

  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    depends_on:
      prometheus:
        condition: service_started
    environment:
      GF_SECURITY_ADMIN_USER: ${IARL_GRAFANA_ADMIN_USER:-admin}
      GF_SECURITY_ADMIN_PASSWORD: ${IARL_GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/iarl.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:${IARL_GRAFANA_HOST_PORT:-3000}:3000"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 30s
    networks: [iarl]

networks:
  iarl: {}

volumes:
  # checkpoints and eval.jsonl of every run: /data/runs/<run>/ in the learner and the evaluator
  runs: {}
  prometheus-data: {}
  grafana-data: {}
