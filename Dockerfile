# periscope in a container: one image for the service (`periscope serve`),
# the Dask scheduler and workers (`dask scheduler`, `dask worker`), and any
# `periscope` subcommand. OpenCL comes from the pyopencl and
# pocl-binary-distribution wheels (PoCL's CPU device, no system OpenCL);
# PoCL links each compiled kernel with the system linker, so the image needs
# binutils' `ld` (nothing else).
#
#   docker build -t periscope .
#   docker run --rm -p 127.0.0.1:8000:8000 -e PERISCOPE_API_KEYS=change-me \
#       -v periscope-data:/data periscope                              # the service
#   docker run --rm periscope bench transport                        # any subcommand
#   docker run --rm --entrypoint dask periscope worker tcp://HOST:8786   # a Dask worker
#
# Job records and files live in the volume /data (PERISCOPE_DATA_DIR). The
# service listens on 0.0.0.0 inside the container, which `periscope serve`
# refuses without API keys: give them in PERISCOPE_API_KEYS (or mount a key
# file and pass --api-key-file), or, only where the published port is
# reachable from this machine alone, choose PERISCOPE_INSECURE_NO_KEYS=1 (as
# docker-compose.yml does). Requests must name a trusted host: loopback names
# by default; set PERISCOPE_ALLOWED_HOSTS to the names clients use (see
# docs/security.md). docker-compose.yml runs the service alone or on a Dask
# cluster (docs/deployment.md).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN apt-get update \
    && apt-get install -y --no-install-recommends binutils \
    && rm -rf /var/lib/apt/lists/*

# An NVIDIA GPU worker (docker-compose.yml's gpu profile) gets the driver's
# OpenCL library from the NVIDIA container toolkit; this entry lets the
# wheel's ICD loader find it. Without that library the entry is skipped.
RUN mkdir -p /etc/OpenCL/vendors \
    && echo libnvidia-opencl.so.1 > /etc/OpenCL/vendors/nvidia.icd

WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY src ./src
COPY engine ./engine
COPY kernels ./kernels
COPY server ./server
COPY client ./client
RUN pip install ".[all]"

# A non-root user, with writable caches for the kernels pyopencl and PoCL
# build (under XDG_CACHE_HOME) and Dask's worker scratch space.
RUN useradd --create-home periscope \
    && mkdir -p /data /home/periscope/.cache/pocl /home/periscope/.cache/pyopencl \
    && chown -R periscope /data /home/periscope/.cache
USER periscope
ENV PERISCOPE_DATA_DIR=/data \
    XDG_CACHE_HOME=/home/periscope/.cache \
    POCL_CACHE_DIR=/home/periscope/.cache/pocl \
    PYOPENCL_CACHE_DIR=/home/periscope/.cache/pyopencl \
    DASK_TEMPORARY_DIRECTORY=/tmp
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000 8786

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"

ENTRYPOINT ["periscope"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
