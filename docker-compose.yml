# periscope built from the Dockerfile, two ways (docs/deployment.md):
#
#   docker compose up --build                 # the service alone (a laptop):
#                                             # API and page on http://localhost:8000/
#   docker compose --profile cluster up --build api worker      # on a Dask cluster
#   docker compose --profile cluster up api worker --scale worker=4
#   docker compose --profile gpu up api gpu-worker              # NVIDIA OpenCL workers
#   docker compose run --rm periscope simulate --setup nature2019 ...   # any subcommand
#
# `api` runs the service with --scheduler tcp://scheduler:8786: it keeps the
# job records and files (volume periscope-cluster-data) and sends each job's
# work to the `scheduler`, whose `worker`s compute it; workers need no volume.
# The port is published on 127.0.0.1 only, so the service runs without API
# keys as an explicit choice (PERISCOPE_INSECURE_NO_KEYS). Before publishing
# it beyond this machine set PERISCOPE_INSECURE_NO_KEYS=0, PERISCOPE_API_KEYS
# (comma-separated) and PERISCOPE_ALLOWED_HOSTS (the names clients use), in
# the environment or a .env file beside this one; the limits below are read
# from there too (see docs/security.md and the README).

x-periscope: &periscope
  build: .
  image: periscope:latest
  restart: unless-stopped

x-service-environment: &service-environment
  PERISCOPE_DATA_DIR: /data
  PERISCOPE_INSECURE_NO_KEYS: ${PERISCOPE_INSECURE_NO_KEYS:-1}
  PERISCOPE_API_KEYS: ${PERISCOPE_API_KEYS:-}
  PERISCOPE_ALLOWED_HOSTS: ${PERISCOPE_ALLOWED_HOSTS:-}
  PERISCOPE_MAX_QUEUED: ${PERISCOPE_MAX_QUEUED:-32}
  PERISCOPE_MAX_UPLOAD_BYTES: ${PERISCOPE_MAX_UPLOAD_BYTES:-536870912}
  PERISCOPE_JOB_TIMEOUT: ${PERISCOPE_JOB_TIMEOUT:-3600}
  PERISCOPE_RETENTION: ${PERISCOPE_RETENTION:-604800}

x-worker: &worker
  <<: *periscope
  profiles: ["cluster"]
  entrypoint: ["dask"]
  command: ["worker", "tcp://scheduler:8786", "--nthreads", "1", "--nworkers", "1", "--no-dashboard"]
  depends_on: [scheduler]
  healthcheck:
    disable: true

services:
  # the embedded service: one container, its own worker processes
  periscope:
    <<: *periscope
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      <<: *service-environment
      PERISCOPE_WORKERS: ${PERISCOPE_WORKERS:-1}
    volumes:
      - periscope-data:/data

  # the service on a Dask cluster
  api:
    <<: *periscope
    profiles: ["cluster", "gpu"]
    command: ["serve", "--host", "0.0.0.0", "--port", "8000", "--scheduler", "tcp://scheduler:8786"]
    ports:
      - "127.0.0.1:8000:8000"
    environment: *service-environment
    volumes:
      - periscope-cluster-data:/data
    depends_on: [scheduler]

  scheduler:
    <<: *periscope
    profiles: ["cluster", "gpu"]
    entrypoint: ["dask"]
    command: ["scheduler", "--no-dashboard"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 8786), 4)"]
      interval: 30s
      timeout: 5s

  worker:
    <<: *worker
    deploy:
      replicas: 2

  # a worker on an NVIDIA GPU (NVIDIA container toolkit on the host)
  gpu-worker:
    <<: *worker
    profiles: ["gpu"]
    environment:
      PERISCOPE_DEVICE: nvidia
      NVIDIA_DRIVER_CAPABILITIES: compute,utility
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  periscope-data:
  periscope-cluster-data:
