# The periscope service built from the Dockerfile: the API and web page on
# http://localhost:8000/, job records and files in ./periscope-data.
#   docker compose up --build
# Any other subcommand:
#   docker compose run --rm periscope simulate --setup nature2019 ...
# Set PERISCOPE_API_KEYS (comma-separated) before publishing the port beyond
# this machine; every PERISCOPE_* limit (see the README) can be set here too.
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
      # PERISCOPE_API_KEYS: "change-me"
    volumes:
      - ./periscope-data:/data
    restart: unless-stopped
