# The IARL training cluster: Zenoh router + learner + N simulated actors (each with its own expert) +
# evaluator + Prometheus + Grafana. From the repository root:
#
#   docker compose -f deploy/docker-compose.yml up -d --build --scale actor=4
#
# Grafana http://127.0.0.1:3000 (dashboard "IARL training"), Prometheus http://127.0.0.1:9090.
# Every size is an environment variable with the paper's value as default (IARL_ITERATION_FRAMES=10000, ...);
# see deploy/README.md. The services run the same `iarl` verbs as `iarl up`; tests/test_deploy_live.py runs these
# very commands as local processes.
#
# Secure by default, as `iarl up`: the one-shot `secrets` service makes this cluster's logins, access rules and the
# learner's signing key on first start (kept on named volumes, files 0600), and every other service mounts only its
# own part of them (deploy/README.md, "The compose cluster"). IARL_INSECURE=1 runs without any of them and says so.
name: iarl

x-iarl: &iarl
  image: ${IARL_IMAGE:-iarl:0.1.0}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    args:
      # a public Debian 12 + Python 3.11 image: `up --build` works on any machine that can pull it. CI builds with
      # the same image made from Debian's packages instead (IARL_BASE_IMAGE=iarl-base:bookworm,
      # scripts/build_base_images.sh, scripts/ci_compose.sh)
      BASE_IMAGE: ${IARL_BASE_IMAGE:-python:3.11-slim-bookworm}
      # PyTorch's CPU wheels (torch 2.13.0+cpu): PyPI's Linux torch is a multi-GB CUDA build. The GPU override
      # gives the learner alone its CUDA torch (docker-compose.gpu.yml)
      TORCH_INDEX_URL: ${IARL_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cpu}
      WHEELS_URL: ${IARL_WHEELS_URL:-}
      GATE_FRAMES: ${IARL_GATE_FRAMES:-50000}
  restart: on-failure
  init: true
  logging: &logging
    driver: json-file
    options: {max-size: "${IARL_LOG_MAX_SIZE:-10m}", max-file: "${IARL_LOG_MAX_FILES:-5}"}
  depends_on:
    secrets:
      condition: service_completed_successfully
    router:
      condition: service_started
  environment: &iarl-env
    IARL_LOG: ${IARL_LOG:-INFO}
    OMP_NUM_THREADS: "1"
    # 1: no logins, no access rules, unsigned weights (each service says so when it starts); 0: secure
    IARL_INSECURE: ${IARL_INSECURE:-0}
    # TLS towards the router (deploy/README.md, "Across hosts with TLS"): connect to tls/router:7447 with
    # IARL_ROUTER_ENDPOINT and mount the PEM files (e.g. a ./pki folder); empty: plain TCP
    IARL_TLS_CA: ${IARL_TLS_CA:-}
    IARL_TLS_CERT: ${IARL_TLS_CERT:-}
    IARL_TLS_KEY: ${IARL_TLS_KEY:-}
  stop_grace_period: 30s
  networks: [iarl]

services:
  secrets:
    # one-shot, before every other service (each waits for it to complete): `iarl secrets` makes or completes the
    # cluster's credentials on the `secrets` volume (0700 folder, 0600 files; a later `up` keeps the passwords and
    # the learner's key, `down -v` deletes them) and copies to one volume per kind of service only what it needs:
    # router (logins, access rules), learner (its login, the signing key), evaluator and actors (their logins, the
    # learner's public key). IARL_ACTOR_SLOTS logins actor<k>/expert<k> are made ahead: the last IARL_DRONE_SLOTS
    # of them for real drones (deploy/README.md, "Attach a real drone"), the others for the actor replicas.
    image: ${IARL_IMAGE:-iarl:0.1.0}
    command:
      - secrets
      - --run
      - ${IARL_RUN:-iarl}
      - --actors
      - ${IARL_ACTOR_SLOTS:-9}
      # each replica's login may key the drones it flies (IARL_ENVS, below)
      - --envs
      - ${IARL_ENVS:-1}
      - --out
      - /secrets/all
      - --split
      - /secrets
    restart: on-failure
    init: true
    logging: *logging
    # it talks to no one
    network_mode: none
    deploy:
      resources:
        limits: {cpus: "0.5", memory: "256m"}
    healthcheck:
      disable: true
    volumes:
      - secrets:/secrets/all
      - secrets-router:/secrets/router
      - secrets-learner:/secrets/learner
      - secrets-evaluator:/secrets/evaluator
      - secrets-actors:/secrets/actors

  router:
    # `iarl router` from the iarl image (the zenoh runtime of constraints.txt' eclipse-zenoh binding): scraped by
    # Prometheus on 9104. The official zenohd image instead: docker-compose.zenohd.yml (no /metrics there).
    image: ${IARL_IMAGE:-iarl:0.1.0}
    # iarl-login adds --usrpwd-file and --acl-file from the router's secrets volume (or, with IARL_INSECURE=1,
    # --insecure); TLS: IARL_ROUTER_LISTEN=tls/... and IARL_ROUTER_TLS_* (deploy/README.md, "Threat model")
    entrypoint: [iarl-login]
    command: [router, --listen, "${IARL_ROUTER_LISTEN:-tcp/0.0.0.0:7447}", --metrics-port, "9104"]
    restart: unless-stopped
    init: true
    logging: *logging
    depends_on:
      secrets:
        condition: service_completed_successfully
    volumes:
      - secrets-router:/secrets/router:ro
    deploy:
      resources:
        limits: {cpus: "${IARL_ROUTER_CPUS:-1}", memory: "${IARL_ROUTER_MEMORY:-512m}"}
    ports:
      # for an actor outside this compose network (a real drone's companion computer, `iarl up` elsewhere):
      # loopback of the host only by default; see deploy/README.md before publishing it wider
      - "127.0.0.1:${IARL_ROUTER_HOST_PORT:-7447}:7447"
    environment:
      IARL_LOG: ${IARL_LOG:-INFO}
      IARL_INSECURE: ${IARL_INSECURE:-0}
      IARL_ROUTER_TLS_CERT: ${IARL_ROUTER_TLS_CERT:-}
      IARL_ROUTER_TLS_KEY: ${IARL_ROUTER_TLS_KEY:-}
      IARL_TLS_CA: ${IARL_TLS_CA:-}
      IARL_MTLS: ${IARL_MTLS:-0}
    healthcheck:
      # its /metrics answers (iarl-healthcheck finds the --metrics-port of every iarl process in the container)
      test: ["CMD", "iarl-healthcheck"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 10s
    networks: [iarl]

  learner:
    <<: *iarl
    # iarl-login adds --user learner, --password-file and --signing-key from the learner's secrets volume
    entrypoint: [iarl-login]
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
      # serve the final weights and iarl_learner_done = 1 for 30 s after the end: Prometheus scrapes it every
      # 5 s, so the IarlLearnerDown alert knows a finished run from a dead learner
      - --linger
      - "30"
    volumes:
      - runs:/data
      - secrets-learner:/secrets/learner:ro
    deploy:
      resources:
        limits: {cpus: "${IARL_LEARNER_CPUS:-2}", memory: "${IARL_LEARNER_MEMORY:-8g}"}
    healthcheck:
      test: ["CMD", "iarl-healthcheck"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s

  actor:
    # one simulated drone + its own expert per replica: `docker compose up --scale actor=N`
    # (N <= IARL_ACTOR_SLOTS - IARL_DRONE_SLOTS: 8 by default).
    # Each replica claims a free login slot k and runs as actor<k> / expert<k> (deploy/iarl-actor-pair.sh)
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
      # simulated drones per replica, flown with one batched policy forward and one expert query a step
      # (`iarl actor --envs`; with the paper's 10,000-frame iterations up to 16 drones in all keep every IARL
      # episode within the learner's policy lag: e.g. --scale actor=2 with IARL_ENVS=8)
      - --envs
      - ${IARL_ENVS:-1}
    environment:
      <<: *iarl-env
      # force the actor's and its expert's name (IARL_INSECURE=1 only: a secure replica has its slot's name)
      IARL_ACTOR_NAME: ${IARL_ACTOR_NAME:-}
      # host networking only (docker-compose.ci.yml): slot k serves its metrics ports + k * this stride
      IARL_ACTOR_SLOT_STRIDE: ${IARL_ACTOR_SLOT_STRIDE:-0}
      # the last slots, kept for real drones: no replica claims them (iarl-actor-pair.sh)
      IARL_DRONE_SLOTS: ${IARL_DRONE_SLOTS:-1}
    volumes:
      # a MAVSDK actor's spool of unacknowledged chunks (runs/<run>/spool/<actor> under /data); a drone's
      # container mounts the same volume (deploy/README.md, "Attach a real drone")
      - spool:/data/runs
      # every slot's actor and expert logins, the slot locks and the learner's public key
      - secrets-actors:/secrets/actors:ro
    deploy:
      resources:
        limits: {cpus: "${IARL_ACTOR_CPUS:-1}", memory: "${IARL_ACTOR_MEMORY:-3g}"}
    healthcheck:
      test: ["CMD", "iarl-healthcheck"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s

  evaluator:
    <<: *iarl
    # iarl-login adds --user evaluator, --password-file and --learner-key from the evaluator's secrets volume
    entrypoint: [iarl-login]
    command:
      - evaluator
      - --algo
      - ${IARL_ALGO:-iarl}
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
      - secrets-evaluator:/secrets/evaluator:ro
    deploy:
      resources:
        limits: {cpus: "${IARL_EVALUATOR_CPUS:-1}", memory: "${IARL_EVALUATOR_MEMORY:-3g}"}
    healthcheck:
      test: ["CMD", "iarl-healthcheck"]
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
      - ./prometheus/rules:/etc/prometheus/rules:ro
      - prometheus-data:/prometheus
    logging: *logging
    deploy:
      resources:
        limits: {cpus: "${IARL_PROMETHEUS_CPUS:-1}", memory: "${IARL_PROMETHEUS_MEMORY:-2g}"}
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
    logging: *logging
    deploy:
      resources:
        limits: {cpus: "${IARL_GRAFANA_CPUS:-1}", memory: "${IARL_GRAFANA_MEMORY:-512m}"}
    depends_on:
      prometheus:
        condition: service_started
    environment:
      GF_SECURITY_ADMIN_USER: ${IARL_GRAFANA_ADMIN_USER:-admin}
      # no default: a dashboard reachable with admin/admin is an open door
      GF_SECURITY_ADMIN_PASSWORD: ${IARL_GRAFANA_ADMIN_PASSWORD:?set IARL_GRAFANA_ADMIN_PASSWORD in deploy/.env}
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
  # MAVSDK actors' spools (runs/<run>/spool/<actor>): chunks not yet acknowledged survive a restart
  spool: {}
  # the cluster's credentials (the secrets service's only), and each kind of service's part of them
  secrets: {}
  secrets-router: {}
  secrets-learner: {}
  secrets-evaluator: {}
  secrets-actors: {}
