# The official Zenoh router image in place of `iarl router`, on top of docker-compose.yml:
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.zenohd.yml up -d
#
# eclipse/zenoh is pinned to the eclipse-zenoh binding of constraints.txt. Its config is zenoh/router.json5 with
# this cluster's logins and access rules switched on: the secrets service writes it (zenohd.json5, on the router's
# secrets volume), so the official router is as secure by default as `iarl router` (deploy/README.md). With
# IARL_INSECURE=1 use `iarl router` instead: this router always requires the logins. It serves no Prometheus
# /metrics: the iarl-router scrape job then shows the router down (IarlTargetDown); drop that job from
# prometheus/prometheus.yml with this override.
services:
  secrets:
    command:
      - secrets
      - --run
      - ${IARL_RUN:-iarl}
      - --actors
      - ${IARL_ACTOR_SLOTS:-9}
      - --out
      - /secrets/all
      - --split
      - /secrets
      - --zenohd-config
      - /etc/zenoh/router.json5
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro

  router:
    image: eclipse/zenoh:1.10.2
    # the image's own entrypoint (zenohd), not iarl-login
    entrypoint: !reset null
    command: ["-c", "/secrets/router/zenohd.json5"]
    environment:
      RUST_LOG: ${IARL_ROUTER_LOG:-info}
    healthcheck:
      # the admin space, over the REST plugin that router.json5 binds to the container's loopback
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
