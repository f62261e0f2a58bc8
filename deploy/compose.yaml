# Glimpse on one machine: a coordinator and any number of workers sharing one frame cache.
#
#   mkdir -p deploy/secrets      # then write secrets/submit-token and secrets/worker-token
#   docker compose -p glimpse -f deploy/compose.yaml up -d --build --scale worker=4
#
# See deploy/README.md. tests/tests/deploy.rs checks every flag here against the binaries.
version: "3.8"

services:
  coordinator:
    image: glimpse:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    entrypoint: [/usr/local/bin/glimpse]
    command:
      - serve
      - --listen
      - 0.0.0.0:50051
      # The journal: jobs, tasks and leases survive a restart on the `state` volume.
      - --state
      - /state/glimpse.db
      - --cache
      - /cache
      # Prometheus /metrics.
      - --metrics
      - 0.0.0.0:9100
      # Clients present the submit token, workers the worker token.
      - --submit-token-file
      - /run/secrets/glimpse_submit_token
      - --worker-token-file
      - /run/secrets/glimpse_worker_token
    ports:
      - "50051:50051" # gRPC: jobs, workers, health, reflection
      - "9100:9100" # metrics
    volumes:
      - state:/state
      - cache:/cache
    secrets:
      - glimpse_submit_token
      - glimpse_worker_token
    stop_grace_period: 30s
    restart: unless-stopped

  worker:
    image: glimpse:latest
    entrypoint: [/usr/local/bin/glimpse-worker]
    command:
      - --coordinator
      - http://coordinator:50051
      # The same cache volume as the coordinator's, at the same path.
      - --cache
      - /cache
      - --token-file
      - /run/secrets/glimpse_worker_token
      - --log-format
      - json
    volumes:
      - cache:/cache
    secrets:
      - glimpse_worker_token
    depends_on:
      - coordinator
    deploy:
      replicas: 2 # or `--scale worker=N`
    # On SIGTERM a worker stops leasing, finishes or releases its task and exits.
    stop_signal: SIGTERM
    stop_grace_period: 90s
    restart: unless-stopped

volumes:
  state: {} # the coordinator's journal
  cache: {} # the shared, content-addressed frame cache

# Files relative to the project directory (by default this file's folder, deploy/).
secrets:
  glimpse_submit_token:
    file: ./secrets/submit-token
  glimpse_worker_token:
    file: ./secrets/worker-token
