# hybrid-egomotion stack: a zenoh router (official eclipse/zenoh image), the batch service and N stream workers.
#
#   cd docker
#   egomotion secure-zenoh --out secure --tls-path /etc/egomotion/tls --vehicles car-1,car-2   # once: mTLS + ACL
#   EGOMOTION_API_KEYS=change-me docker compose up -d --build            # router, service, 2 CPU workers
#   EGOMOTION_WORKERS=4 docker compose up -d                             # scale the CPU workers
#   docker compose --profile gpu up -d                                   # + GPU workers (Dockerfile.cuda)
#
# The router speaks TLS only, wants a client certificate of the deployment's CA and applies the fleet's ACL
# (each vehicle its own keys; only workers declare worker tokens and publish results): its files come from
# `egomotion secure-zenoh` in ${EGOMOTION_ZENOH_SECURE_DIR:-./secure}, and compose refuses to start without them.
# Configuration is environment variables only: every EGOMOTION_* setting of docs/configuration.md, set here or
# in docker/.env. Vehicles stream to tls/<this host>:${EGOMOTION_ZENOH_PORT} with their certificate; users call
# http://<this host>:${EGOMOTION_HTTP_PORT} with "Authorization: Bearer <key>". docs/deployment.md explains it all.
name: egomotion

x-egomotion-image: &egomotion-image
  image: ${EGOMOTION_IMAGE:-egomotion:cpu}
  build:
    context: ..
    dockerfile: docker/Dockerfile

# Shared by the service and the workers: one JSON object a log line, at one level.
x-log-env: &log-env
  EGOMOTION_LOG_LEVEL: ${EGOMOTION_LOG_LEVEL:-INFO}
  EGOMOTION_LOG_JSON: "true"

# How a stream worker reaches the router (an empty value means "not set": the setting keeps its default):
# over TLS, with the worker certificate of the client config secure-zenoh wrote.
x-zenoh-env: &zenoh-env
  <<: *log-env
  EGOMOTION_ZENOH_MODE: client
  EGOMOTION_ZENOH_CONFIG_FILE: /etc/egomotion/zenoh.json5
  EGOMOTION_ZENOH_CONNECT: ${EGOMOTION_ZENOH_CONNECT:-tls/router:7447}
  EGOMOTION_ZENOH_RX_BUFFER_SIZE: ${EGOMOTION_ZENOH_RX_BUFFER_SIZE:-8388608}
  EGOMOTION_ZENOH_MAX_MESSAGE_SIZE: ${EGOMOTION_ZENOH_MAX_MESSAGE_SIZE:-67108864}

# A stream worker: which estimator it serves, how it copes when behind. Replicas split the vehicles between them.
x-worker-env: &worker-env
  <<: *zenoh-env
  EGOMOTION_FRONTEND: ${EGOMOTION_FRONTEND:-classical}
  EGOMOTION_CHECKPOINT: ${EGOMOTION_CHECKPOINT:-}
  EGOMOTION_SIZE: ${EGOMOTION_SIZE:-448x128}
  EGOMOTION_BEHIND_POLICY: ${EGOMOTION_BEHIND_POLICY:-newest}
  EGOMOTION_CONNECT_WAIT_S: "60"

# The secure deployment's files, bind-mounted read-only; create_host_path: false, so that a missing file stops
# compose instead of becoming an empty folder (and never an open router).
x-tls-files: &tls-files
  type: bind
  source: ${EGOMOTION_ZENOH_SECURE_DIR:-./secure}/tls
  target: /etc/egomotion/tls
  read_only: true
  bind:
    create_host_path: false

x-worker: &worker
  command: ["egomotion", "worker"]
  environment:
    <<: *worker-env
  volumes:
    - ${EGOMOTION_MODELS:-models}:/models:ro
    - *tls-files
    - type: bind
      source: ${EGOMOTION_ZENOH_SECURE_DIR:-./secure}/clients/${EGOMOTION_WORKER_CERT:-worker}.json5
      target: /etc/egomotion/zenoh.json5
      read_only: true
      bind:
        create_host_path: false
  depends_on:
    router:
      condition: service_healthy
  healthcheck:
    test: ["CMD", "egomotion-healthcheck", "worker"]
    interval: 30s
    timeout: 10s
    retries: 3
    start_period: 60s
  init: true
  read_only: true
  tmpfs:
    - /tmp
  restart: unless-stopped

services:
  router:
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["-c", "/etc/zenoh/zenoh-router.json5"]
    environment:
      RUST_LOG: ${ZENOH_LOG:-info}
    volumes:
      - type: bind
        source: ${EGOMOTION_ZENOH_SECURE_DIR:-./secure}/router.json5
        target: /etc/zenoh/zenoh-router.json5
        read_only: true
        bind:
          create_host_path: false
      - *tls-files
    ports:
      - "${EGOMOTION_ZENOH_PORT:-7447}:7447/tcp"  # TLS, client certificates required, the fleet's ACL
    healthcheck:
      # the REST plugin on the container's loopback (router.json5, secure-zenoh --rest-port): answers once zenohd is up
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 5s
    init: true
    restart: unless-stopped

  service:
    <<: *egomotion-image
    command: ["python", "-m", "service"]
    environment:
      <<: *log-env
      EGOMOTION_HOST: 0.0.0.0
      EGOMOTION_PORT: "8000"
      EGOMOTION_API_KEYS: ${EGOMOTION_API_KEYS:?set EGOMOTION_API_KEYS to the comma-separated bearer keys of the users}
      EGOMOTION_ADMIN_API_KEYS: ${EGOMOTION_ADMIN_API_KEYS:-}
      EGOMOTION_STATE_DIR: /var/lib/egomotion
      EGOMOTION_DATABASE_URL: ${EGOMOTION_DATABASE_URL:-sqlite:////var/lib/egomotion/db/jobs.sqlite3}
      EGOMOTION_RESULTS_DIR: /var/lib/egomotion/results
      EGOMOTION_DATA_ROOT: /data
      EGOMOTION_MODELS_DIR: /models
      EGOMOTION_EXECUTOR: ${EGOMOTION_EXECUTOR:-local}
      EGOMOTION_RAY_ADDRESS: ${EGOMOTION_RAY_ADDRESS:-}
      EGOMOTION_CONCURRENCY: ${EGOMOTION_CONCURRENCY:-1}
      EGOMOTION_MAX_UPLOAD_BYTES: ${EGOMOTION_MAX_UPLOAD_BYTES:-536870912}
    volumes:
      - database:/var/lib/egomotion/db
      - results:/var/lib/egomotion/results
      - ${EGOMOTION_DATASETS:-datasets}:/data:ro
      - ${EGOMOTION_MODELS:-models}:/models:ro
    ports:
      - "${EGOMOTION_HTTP_PORT:-8000}:8000/tcp"
    healthcheck:
      test: ["CMD", "egomotion-healthcheck", "http", "http://127.0.0.1:8000/readyz"]
      interval: 30s
      timeout: 10s
      retries: 3
      start_period: 60s
    init: true
    restart: unless-stopped

  worker:
    <<: [*egomotion-image, *worker]
    deploy:
      replicas: ${EGOMOTION_WORKERS:-2}

  worker-gpu:
    <<: *worker
    profiles: ["gpu"]
    image: ${EGOMOTION_CUDA_IMAGE:-egomotion:cuda}
    environment:
      <<: *worker-env
      EGOMOTION_DEVICE: cuda  # the learned front end runs torch on the reserved GPU
    build:
      context: ..
      dockerfile: docker/Dockerfile.cuda
    deploy:
      replicas: ${EGOMOTION_GPU_WORKERS:-1}
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  database: {}
  results: {}
  datasets: {}
  models: {}
