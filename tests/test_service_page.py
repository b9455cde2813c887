"""The web page at ``/`` in a real headless browser (Debian's chromium, driven by Playwright).

Choose a setup file, drop a capture on the drop zone (a simulated ``.npy``,
and a generated DNG burst whose setup crops the wall out of the sensor),
submit, watch the job succeed and check that the reconstruction, the
measurement and the report figure are shown as images, with the occluder's
position.

Needs ``/usr/bin/chromium`` (``make test`` installs it when run as root). In
CI (``CI`` set) a missing browser is a failure, elsewhere a skip.
"""

from __future__ import annotations

import base64
import io
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import bare_wall
from service_harness import (  # noqa: F401  (fixtures)
    OCCLUDER,
    JobFiles,
    RawFiles,
    Server,
    job_files,
    raw_files,
    shared_server,
)

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture
def page(tmp_path: Path):
    if not CHROMIUM.exists():
        reason = f"{CHROMIUM} missing (make test installs Debian's chromium when run as root)"
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS, headless=True)
        try:
            context = browser.new_context(viewport={"width": 1200, "height": 1400})
            yield context.new_page()
        finally:
            browser.close()


def _drop(page, selector: str, name: str, data: bytes, *more: tuple[str, bytes]) -> None:
    """Drop files (a name and its bytes each) on ``selector``, as a user drags them there."""
    files = [(name, data), *more]
    transfer = page.evaluate_handle(
        """(files) => {
            const dt = new DataTransfer();
            for (const [name, b64] of files) {
                const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
                dt.items.add(new File([bytes], name));
            }
            return dt;
        }""",
        [[n, base64.b64encode(d).decode()] for n, d in files],
    )
    page.dispatch_event(selector, "drop", {"dataTransfer": transfer})


def _wait_for_success_and_images(page) -> None:
    """Until the job shows ``succeeded`` and the three result images have loaded."""
    page.wait_for_function(
        "document.getElementById('job-state').textContent === 'succeeded'", timeout=120_000
    )
    for img in ("#scene-img", "#measurement-img", "#report-img"):
        page.wait_for_function(
            f"document.querySelector('{img}').complete && "
            f"document.querySelector('{img}').naturalWidth > 0",
            timeout=30_000,
        )


def _natural_width(page, selector: str) -> int:
    return int(page.eval_on_selector(selector, "img => img.complete ? img.naturalWidth : 0"))


def test_page_submits_a_job_and_shows_the_result(
    page, shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(shared_server.url + "/")
    page.wait_for_selector("#preset option[value=nature2019]", state="attached")

    page.click("#submit")  # nothing chosen yet: the page says what is missing
    assert "capture" in page.inner_text("#form-error").lower()

    page.check("input[name=setup-kind][value=file]")
    page.set_input_files("#setup-file", str(job_files.setup))
    _drop(page, "#drop-zone", "wall.npy", job_files.capture.read_bytes())
    assert "wall.npy" in page.inner_text("#capture-list")
    page.fill("#occluder", OCCLUDER)
    page.click("#submit")

    _wait_for_success_and_images(page)
    assert _natural_width(page, "#scene-img") == 7  # the small setup's scene: 6 x 7
    assert _natural_width(page, "#measurement-img") == 20  # its wall: 16 x 20
    assert _natural_width(page, "#report-img") > 400
    assert page.is_visible("#scene-img") and page.is_visible("#measurement-img")
    assert page.inner_text("#occluder-position") == "0.4700, 0.5700, 0.2040"
    assert not page.is_visible("#job-warnings")  # a given position: nothing to warn of
    page.wait_for_selector("#jobs-body tr.job-row")
    assert "wall.npy" in page.inner_text("#jobs-body")
    page.screenshot(path=str(tmp_path / "page.png"), full_page=True)
    assert not errors, errors


def test_page_warns_when_the_position_is_not_trusted(
    page, shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    """A bare wall (noise, no shadow), localized: the result shows a visible warning."""
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(shared_server.url + "/")
    page.wait_for_selector("#preset option[value=nature2019]", state="attached")
    page.check("input[name=setup-kind][value=file]")
    page.set_input_files("#setup-file", str(job_files.setup))
    buffer = io.BytesIO()
    np.save(buffer, bare_wall((16, 20)))
    _drop(page, "#drop-zone", "bare.npy", buffer.getvalue())
    page.click("#submit")
    _wait_for_success_and_images(page)
    assert page.is_visible("#job-warnings")
    text = page.inner_text("#job-warnings")
    assert text.startswith("Warning: the occluder position is not trusted"), text
    page.screenshot(path=str(tmp_path / "warned.png"), full_page=True)
    assert not errors, errors


def test_page_submits_a_dng_burst_and_shows_the_result(
    page, shared_server: Server, raw_files: RawFiles
) -> None:
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(shared_server.url + "/")
    page.wait_for_selector("#preset option[value=nature2019]", state="attached")
    page.check("input[name=setup-kind][value=file]")
    page.set_input_files("#setup-file", str(raw_files.setup))
    first, *rest = ((f.name, f.read_bytes()) for f in raw_files.frames)
    _drop(page, "#drop-zone", *first, *rest)
    listed = page.inner_text("#capture-list")
    assert all(f.name in listed for f in raw_files.frames), listed
    page.fill("#occluder", OCCLUDER)
    page.click("#submit")

    _wait_for_success_and_images(page)
    assert _natural_width(page, "#scene-img") == 7
    assert _natural_width(page, "#measurement-img") == 20  # the crop, on the wall grid
    assert page.is_visible("#scene-img") and page.is_visible("#measurement-img")
    assert page.inner_text("#occluder-position") == "0.4700, 0.5700, 0.2040"
    page.wait_for_selector("#jobs-body tr.job-row")
    assert "frame0.dng" in page.inner_text("#jobs-body")
    assert not errors, errors


@pytest.mark.parametrize("name", ["wall.npy", "photo.dng"])
def test_page_shows_a_refused_submission(page, shared_server: Server, name: str) -> None:
    page.goto(shared_server.url + "/")
    page.wait_for_selector("#preset option[value=nature2019]", state="attached")
    _drop(page, "#drop-zone", name, b"definitely not an array, nor a raw photo")
    page.select_option("#preset", "nature2019")
    page.click("#submit")
    page.wait_for_function("document.getElementById('form-error').textContent.length > 0")
    message = page.inner_text("#form-error")
    assert message.startswith(name + ":") and "invalid_capture" in message, message


def test_page_sends_the_flat_field(
    page, shared_server: Server, job_files: JobFiles, tmp_path: Path
) -> None:
    """The optional flat-field input reaches the service: a black one is refused on the page."""
    black = tmp_path / "black.npy"
    np.save(black, np.zeros_like(np.load(job_files.capture)))
    page.goto(shared_server.url + "/")
    page.wait_for_selector("#preset option[value=nature2019]", state="attached")
    page.check("input[name=setup-kind][value=file]")
    page.set_input_files("#setup-file", str(job_files.setup))
    _drop(page, "#drop-zone", "wall.npy", job_files.capture.read_bytes())
    page.set_input_files("#flat-field", str(black))
    page.click("#submit")
    page.wait_for_function("document.getElementById('form-error').textContent.length > 0")
    message = page.inner_text("#form-error")
    assert "flat field" in message and "black.npy" in message, message
