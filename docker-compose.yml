# One service built from the Dockerfile. Until the service issue adds
# `periscope serve`, it prints `periscope --help`; run a subcommand with
#   docker compose run --rm periscope simulate --setup nature2019 ...
# (once the service exists: command serve --host 0.0.0.0 --port 8000, ports 8000:8000).
services:
  periscope:
    build: .
    image: periscope:latest
    volumes:
      - ./periscope-data:/data
