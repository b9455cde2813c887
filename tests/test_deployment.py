"""The Dockerfile and docker-compose.yml, checked without a Docker engine.

* ``docker-compose config`` (Debian's docker-compose validates the file
  offline) accepts the compose file, with each profile;
* each compose service runs the same invocation as the tests that start
  those processes directly (:mod:`cluster_harness`, the image's ``CMD``);
* the image installs the extras ``pyproject.toml`` declares, copies every
  source folder the package maps, and runs as a non-root user with writable
  caches and a health check.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest
from cluster_harness import SCHEDULER_COMMAND, api_arguments, worker_command

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = (ROOT / "Dockerfile").read_text()
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: Where the compose file's services reach the scheduler (its default port).
SCHEDULER = "tcp://scheduler:8786"


def _compose() -> dict:
    yaml = pytest.importorskip("yaml")
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _argv(service: dict) -> list[str]:
    """The service's entrypoint and command, as one argument list."""
    entrypoint = service.get("entrypoint") or json.loads(
        re.search(r"^ENTRYPOINT (\[.*\])$", DOCKERFILE, re.M).group(1)
    )
    return [*entrypoint, *service["command"]]


def _image_cmd() -> list[str]:
    return json.loads(re.search(r"^CMD (\[.*\])$", DOCKERFILE, re.M).group(1))


@pytest.mark.parametrize("profile", [None, "cluster", "gpu"])
def test_docker_compose_config_accepts_the_file(profile: str | None) -> None:
    tool = shutil.which("docker-compose")
    if tool is None:
        if os.environ.get("CI") == "true":
            pytest.fail("docker-compose missing (make compose installs it)")
        pytest.skip("docker-compose missing: `make compose` installs it (as root)")
    argv = [tool, "-f", str(ROOT / "docker-compose.yml")]
    if profile:
        argv += ["--profile", profile]
    proc = subprocess.run(
        [*argv, "config", "-q"], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert proc.returncode == 0, proc.stderr


def test_each_service_runs_what_the_tests_run() -> None:
    services = _compose()["services"]
    assert _argv(services["scheduler"]) == list(SCHEDULER_COMMAND)
    for name in ("worker", "gpu-worker"):
        assert _argv(services[name]) == list(worker_command(SCHEDULER)), name
    assert _argv(services["periscope"]) == ["periscope", *_image_cmd()]
    assert _argv(services["api"]) == ["periscope", *_image_cmd(), *api_arguments(SCHEDULER)]


def test_compose_profiles_keep_the_embedded_service_the_default() -> None:
    services = _compose()["services"]
    assert "profiles" not in services["periscope"]  # plain `docker compose up`
    assert {"cluster", "gpu"} <= set(services["api"]["profiles"])
    assert services["worker"]["profiles"] == ["cluster"]
    assert services["worker"]["deploy"]["replicas"] == 2
    assert services["gpu-worker"]["profiles"] == ["gpu"]
    volumes = _compose()["volumes"]
    for name in ("periscope", "api"):
        (mount,) = services[name]["volumes"]
        assert mount.split(":")[0] in volumes and mount.endswith(":/data"), mount
    for name in ("periscope", "api"):
        env = services[name]["environment"]
        assert "PERISCOPE_API_KEYS" in env and "PERISCOPE_MAX_QUEUED" in env, name


def test_the_image_installs_what_pyproject_declares() -> None:
    extras = PYPROJECT["project"]["optional-dependencies"]
    installed = re.findall(r'pip install "\.\[([a-z,]+)\]"', DOCKERFILE)
    assert installed == ["all"], installed
    (members,) = re.findall(r"periscope\[([a-z,]+)\]", " ".join(extras["all"]))
    assert set(members.split(",")) == set(extras) - {"all", "test"}
    assert {"dask", "distributed"} <= {re.split(r"[<>=]", r)[0] for r in extras["cluster"]}
    roots = {p.split("/")[0] for p in PYPROJECT["tool"]["setuptools"]["package-dir"].values()}
    copied = set(re.findall(r"^COPY (\S+) \./\1$", DOCKERFILE, re.M))
    assert roots <= copied, roots - copied


def test_the_image_runs_as_a_user_with_caches_and_a_health_check() -> None:
    assert re.search(r"^FROM python:3\.11-slim$", DOCKERFILE, re.M)
    assert re.search(r"^USER periscope$", DOCKERFILE, re.M)
    for var in ("XDG_CACHE_HOME", "POCL_CACHE_DIR", "PYOPENCL_CACHE_DIR"):
        assert re.search(rf"{var}=/home/periscope/\.cache", DOCKERFILE), var
    assert "chown -R periscope /data /home/periscope/.cache" in DOCKERFILE
    assert re.search(r"^HEALTHCHECK .*\n.*/healthz", DOCKERFILE, re.M)
    assert re.search(r'^VOLUME \["/data"\]$', DOCKERFILE, re.M)
