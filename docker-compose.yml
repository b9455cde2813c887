# The periscope service built from the Dockerfile: the API and web page on
# http://localhost:8000/, job records and files in ./periscope-data.
#   docker compose up --build
# Any other subcommand:
#   docker compose run --rm periscope simulate --setup nature2019 ...
# The port is published on 127.0.0.1 only, so this file runs the service
# without API keys as an explicit choice (PERISCOPE_INSECURE_NO_KEYS: the
# server listens on 0.0.0.0 inside the container and refuses that without
# keys otherwise). Before publishing the port beyond this machine, remove
# that line, set PERISCOPE_API_KEYS (comma-separated) and list the names
# clients use in PERISCOPE_ALLOWED_HOSTS. Every PERISCOPE_* limit (see
# docs/security.md and the README) can be set here too.
services:
  periscope:
    build: .
    image: periscope:latest
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      PERISCOPE_DATA_DIR: /data
      PERISCOPE_WORKERS: "1"
      PERISCOPE_INSECURE_NO_KEYS: "1"   # loopback-only port; see above
      # PERISCOPE_API_KEYS: "change-me"
      # PERISCOPE_ALLOWED_HOSTS: "localhost,127.0.0.1,periscope.example.org"
    volumes:
      - ./periscope-data:/data
    restart: unless-stopped
