# Deployment of the FCGF6D pose service: the service, its model store, training, monitoring.
#
#   docker compose up -d                    GPU service + Prometheus + Grafana
#   docker compose --profile cpu up -d      the same with the CPU service, no GPU needed
#   docker compose run --rm trainer         onboard the meshes in data/$ONBOARD_MODELS (GPU):
#                                           render, train, calibrate, publish, promote; the
#                                           running service hot-reloads the new version
#   docker compose run --rm trainer-cpu     the same on CPU
#
# How the profiles give exactly that: the GPU service is in profile `gpu`, and `.env` beside this
# file sets COMPOSE_PROFILES=gpu, which compose uses only when no --profile flag is given. So a
# plain `up` enables `gpu`, while `--profile cpu` enables `cpu` alone (not `gpu`). Services with
# no profile (models-init, prometheus, grafana) run in both. The trainers are in profiles of
# their own and start only when named (`run trainer`) or their profile is given.
# See docs/deploy.md. Accepted by docker-compose >= 1.28 and docker compose v2.

x-service-env: &service-env
  POSE_MODEL_STORE: /models
  POSE_MODEL: ${POSE_MODEL:-lmo@production}
  POSE_DEVICE: cuda
  POSE_LOG_FORMAT: json
  # POST /v1/reload is off (403) unless a token is set in .env; then it needs Authorization: Bearer.
  POSE_ADMIN_TOKEN: ${POSE_ADMIN_TOKEN:-}

x-service: &service
  restart: unless-stopped
  ports:
    # Loopback only unless POSE_BIND (e.g. 0.0.0.0 behind a firewall or a proxy) says otherwise.
    - "${POSE_BIND:-127.0.0.1}:${POSE_PORT:-8000}:8000"
  volumes:
    # Read-only: the service only reads the store; the trainer writes it.
    - models:/models:ro
  depends_on:
    models-init:
      condition: service_completed_successfully
  # Healthcheck: the image's HEALTHCHECK (GET /healthz every 15 s, 120 s start period).
  # SIGTERM, then in-flight requests get POSE_SHUTDOWN_GRACE_S (15 s) before the process exits.
  stop_signal: SIGTERM
  stop_grace_period: 30s

x-trainer: &trainer
  restart: "no"
  # Onboarding (`python -m training.onboard`, docs/own_objects.md): the meshes of a BOP models
  # folder in, NAME@k published to the shared store and promoted to production; a running service
  # that serves NAME@production (POSE_MODEL) hot-reloads it. Paths are relative to /workspace,
  # where ./data is mounted. --resume: a rerun after a failure starts at the failed stage. One
  # process: it trains on one GPU (--device auto).
  entrypoint: [python, -m, training.onboard]
  command:
    - --models
    - data/${ONBOARD_MODELS:-hope/models}
    - --name
    - ${POSE_MODEL_NAME:-hope}
    - --budget
    - ${ONBOARD_BUDGET:-quick}
    - --store
    - /models
    - --promote
    - production
    - --work
    - runs/${TRAIN_RUN:-onboard}
    - --real-negatives
    - data/real_ycbv/test
    - --resume
  volumes:
    - models:/models
    - runs:/workspace/runs
    # Training data (BOP object models, rendered or real scenes), read-only.
    - ${POSE_DATA_DIR:-./data}:/workspace/data:ro
  # DataLoader workers share batches through /dev/shm.
  shm_size: 2gb
  depends_on:
    models-init:
      condition: service_completed_successfully
  stop_signal: SIGTERM
  stop_grace_period: 60s

services:
  # Copies the bundled model store into the `models` volume when the volume is empty, then exits.
  models-init:
    build:
      context: .
      dockerfile: docker/models-seed.Dockerfile
    image: fcgf6d/pose-models-seed:latest
    volumes:
      - models:/store
    restart: "no"

  service:
    <<: *service
    profiles: [gpu]
    build:
      context: .
      dockerfile: docker/service.Dockerfile
    image: fcgf6d/pose-service:gpu
    environment: *service-env
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  service-cpu:
    <<: *service
    profiles: [cpu]
    build:
      context: .
      dockerfile: docker/service.Dockerfile
      args:
        BASE_IMAGE: ubuntu:24.04
        TORCH_INDEX: https://download.pytorch.org/whl/cpu
    image: fcgf6d/pose-service:cpu
    environment:
      <<: *service-env
      POSE_DEVICE: cpu

  trainer:
    <<: *trainer
    profiles: [train]
    build:
      context: .
      dockerfile: docker/train.Dockerfile
    image: fcgf6d/pose-train:gpu
    environment:
      # Training alone under torchrun (`run --rm --entrypoint train-entrypoint trainer --config ...`):
      # empty = one worker per visible GPU (docker/train-entrypoint.sh).
      NPROC_PER_NODE: ${NPROC_PER_NODE:-}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: all
              capabilities: [gpu]

  trainer-cpu:
    <<: *trainer
    profiles: [train-cpu]
    build:
      context: .
      dockerfile: docker/train.Dockerfile
      args:
        BASE_IMAGE: ubuntu:24.04
        TORCH_INDEX: https://download.pytorch.org/whl/cpu
    image: fcgf6d/pose-train:cpu
    environment:
      NPROC_PER_NODE: ${NPROC_PER_NODE:-1}

  prometheus:
    image: prom/prometheus:v2.55.1
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      # No --web.enable-lifecycle: it would let anyone who reaches the port POST /-/quit.
    volumes:
      - ./docker/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./docker/prometheus-rules.yml:/etc/prometheus/prometheus-rules.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:${PROMETHEUS_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 10s
      timeout: 5s
      retries: 5

  grafana:
    image: grafana/grafana:11.3.0
    restart: unless-stopped
    environment:
      GF_SECURITY_ADMIN_USER: ${GRAFANA_ADMIN_USER:-admin}
      # No default password: read from the secret file below (Grafana does not start without it).
      GF_SECURITY_ADMIN_PASSWORD__FILE: /run/secrets/grafana_admin_password
      GF_AUTH_ANONYMOUS_ENABLED: ${GRAFANA_ANONYMOUS:-false}
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/pose-service.json
      GF_ANALYTICS_REPORTING_ENABLED: "false"
    volumes:
      - ./docker/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./docker/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    secrets:
      - grafana_admin_password
    ports:
      - "127.0.0.1:${GRAFANA_PORT:-3000}:3000"
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 5s
      retries: 5


  # ---- profile `scale`: replicas behind a load balancer, the model store in a bucket ----------
  #   docker compose --profile scale up -d --scale pose=3     then http://127.0.0.1:8080
  # MinIO holds the store (s3://models/store); models-upload copies the served version of the
  # bundled store into it once; every `pose` replica follows POSE_MODEL there (hot reload when the
  # alias moves) with its own verified local cache; Envoy routes to replicas whose /readyz is 200;
  # Prometheus finds the replicas by DNS (docker/prometheus.yml, job pose-service). docs/deploy.md.
  minio:
    profiles: [scale]
    image: minio/minio:RELEASE.2024-10-13T13-34-11Z
    restart: unless-stopped
    command: [server, /data, --console-address, ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-pose-models}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-change-this-password}
    volumes:
      - minio-data:/data
    # The S3 API stays on the compose network; the console on loopback only.
    ports:
      - "127.0.0.1:${MINIO_CONSOLE_PORT:-9001}:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 12

  models-upload:
    profiles: [scale]
    build:
      context: .
      dockerfile: docker/service.Dockerfile
      args:
        BASE_IMAGE: ubuntu:24.04
        TORCH_INDEX: https://download.pytorch.org/whl/cpu
    image: fcgf6d/pose-service:cpu
    restart: "no"
    environment: &s3-env
      AWS_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-pose-models}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-change-this-password}
      AWS_REGION: us-east-1
    # Copies only the served version (and its aliases); a second run finds it there and copies nothing.
    command: [python, -m, model_store, copy, /models, "s3://models/store", --ref, "${POSE_MODEL:-lmo@production}", --create-bucket]
    depends_on:
      minio:
        condition: service_healthy

  pose:
    profiles: [scale]
    build:
      context: .
      dockerfile: docker/service.Dockerfile
      args:
        BASE_IMAGE: ubuntu:24.04
        TORCH_INDEX: https://download.pytorch.org/whl/cpu
    image: fcgf6d/pose-service:cpu
    restart: unless-stopped
    environment:
      <<: *s3-env
      POSE_MODEL_STORE: s3://models/store
      POSE_MODEL: ${POSE_MODEL:-lmo@production}
      POSE_DEVICE: cpu
      POSE_LOG_FORMAT: json
      POSE_RELOAD_POLL_S: "2"
    # No published port: replicas are reached through `lb` (and scraped by Prometheus) only.
    expose:
      - "8000"
    depends_on:
      models-upload:
        condition: service_completed_successfully
    stop_signal: SIGTERM
    stop_grace_period: 30s

  lb:
    profiles: [scale]
    image: envoyproxy/envoy:v1.31.0
    restart: unless-stopped
    command: [envoy, -c, /etc/envoy/envoy.yaml, --log-level, warn]
    volumes:
      - ./docker/envoy-scale.yaml:/etc/envoy/envoy.yaml:ro
    ports:
      - "${POSE_BIND:-127.0.0.1}:${POSE_SCALE_PORT:-8080}:8000"
    depends_on:
      - pose

secrets:
  # printf %s "$(openssl rand -hex 16)" > docker/secrets/grafana_admin_password  (docs/deploy.md)
  grafana_admin_password:
    file: ${GRAFANA_ADMIN_PASSWORD_FILE:-./docker/secrets/grafana_admin_password}

volumes:
  # The model store shared by the service(s) and the trainer; seeded by models-init.
  models:
  runs:
  prometheus-data:
  grafana-data:
  minio-data:
