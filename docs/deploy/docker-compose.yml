# Two phasematch replicas behind nginx (docs/operations.md, "Replicas behind a load balancer").
#   PHASEMATCH_SECRET=$(openssl rand -base64 32) docker compose -f docs/deploy/docker-compose.yml up
# serves ./bundles/current on http://127.0.0.1:8080. A rolling change of bundle: publish the
# new bundle at ./bundles/current, then restart one replica at a time, waiting for it to be
# healthy before the next:
#   docker compose -f docs/deploy/docker-compose.yml restart replica1   # then replica2
# (or POST /v1/admin/reload to each replica in turn, with PHASEMATCH_ADMIN_TOKEN set).
name: phasematch

x-replica: &replica
  build: ../..
  image: phasematch
  environment:
    PHASEMATCH_SECRET: ${PHASEMATCH_SECRET:?set one secret shared by every replica}
    PHASEMATCH_WORKERS: "1"  # one worker per container; scale with replicas
  volumes:
    # the folder that holds bundles, read-only (publishing renames inside it)
    - ../../bundles:/bundles:ro
  entrypoint: ["phasematch", "serve", "/bundles/current"]
  restart: unless-stopped
  stop_grace_period: 30s  # uvicorn finishes the requests in flight on SIGTERM

services:
  replica1: *replica
  replica2: *replica
  nginx:
    image: nginx:1.27
    ports: ["127.0.0.1:8080:8080"]
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      replica1: {condition: service_healthy}
      replica2: {condition: service_healthy}
