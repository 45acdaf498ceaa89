# The official Zenoh router image in place of `iarl router`, on top of docker-compose.yml:
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.zenohd.yml up -d
#
# eclipse/zenoh is pinned to the eclipse-zenoh binding of constraints.txt and configured by zenoh/router.json5
# (auth and access control: see deploy/README.md). It serves no Prometheus /metrics: the iarl-router scrape job
# then shows the router down (IarlTargetDown); drop that job from prometheus/prometheus.yml with this override.
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    environment:
      RUST_LOG: ${IARL_ROUTER_LOG:-info}
    healthcheck:
      # the admin space, over the REST plugin that router.json5 binds to the container's loopback
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
