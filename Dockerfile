# periscope in a container: the `periscope` command line on PoCL's CPU device.
# OpenCL comes from the pyopencl and pocl-binary-distribution wheels (no
# system OpenCL); PoCL links each compiled kernel with the system linker, so
# the image needs binutils' `ld` (nothing else).
#
#   docker build -t periscope .
#   docker run --rm periscope                      # periscope --help
#   docker run --rm periscope bench transport      # any subcommand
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

ENTRYPOINT ["periscope"]
# The service (`periscope serve --host 0.0.0.0 --port 8000`, with EXPOSE 8000)
# becomes the default command when the service issue lands; until then the
# image shows the command line's help.
CMD ["--help"]
