# periscope in a container: the service (`periscope serve`) on PoCL's CPU
# device by default, or any `periscope` subcommand. OpenCL comes from the
# pyopencl and pocl-binary-distribution wheels (no system OpenCL); PoCL links
# each compiled kernel with the system linker, so the image needs binutils'
# `ld` (nothing else).
#
#   docker build -t periscope .
#   docker run --rm -p 127.0.0.1:8000:8000 -e PERISCOPE_API_KEYS=change-me \
#       -v periscope-data:/data periscope                              # the service
#   docker run --rm periscope bench transport                        # any subcommand
#
# Job records and files live in the volume /data (PERISCOPE_DATA_DIR). The
# service listens on 0.0.0.0 inside the container, which `periscope serve`
# refuses without API keys: give them in PERISCOPE_API_KEYS (or mount a key
# file and pass --api-key-file), or, only where the published port is
# reachable from this machine alone, choose PERISCOPE_INSECURE_NO_KEYS=1 (as
# docker-compose.yml does). Requests must name a trusted host: loopback names
# by default; set PERISCOPE_ALLOWED_HOSTS to the names clients use (see
# docs/security.md).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN apt-get update \
    && apt-get install -y --no-install-recommends binutils \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY src ./src
COPY engine ./engine
COPY kernels ./kernels
COPY server ./server
COPY client ./client
RUN pip install ".[all]"

RUN useradd --create-home periscope && mkdir /data && chown periscope /data
USER periscope
WORKDIR /data
ENV PERISCOPE_DATA_DIR=/data
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"

ENTRYPOINT ["periscope"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
