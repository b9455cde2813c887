"""Shared helpers for the periscope tests.

The helpers here re-derive the public conventions from the issue text (cell
centres, orderings, the D²/r⁴ integrand) instead of calling the engine's own
grid methods, so that a test comparing the engine with them can fail when
the engine gets a convention wrong.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from periscope.engine.model.geometry import Occluder, OccluderPart
from periscope.engine.model.grids import Emitter
from periscope.engine.model.setup import Setup, load_setup

#: A small version of the paper's geometry as TOML (the published ranges,
#: tiny grids). Tests derive bad setups from it by text substitution.
SMALL_TOML = """\
name = "small"

[scene]
x_range = [0.0162, 0.429]
z_range = [0.1282, 0.4445]
shape = [6, 7]
subsamples = 3

[wall]
distance = 1.03
x_range = [0.5128, 0.9500]
z_range = [0.0482, 0.4854]
shape = [16, 20]

[emitter]
falloff_vertical = 20
falloff_horizontal = 1

[occluder]
shape = "plate"
size = [0.077, 0.075]
stand_width = 0.007
position = [0.470, 0.570, 0.204]

[search]
x = [0.1, 0.6]
y = [0.1, 0.6]
z = [0.0, 0.3]
"""

#: A chair of boxes, ((x, y, z) offset, (x, y, z) size) in metres: seat, back
#: and four legs.
CHAIR_BOXES = (
    ((0.0, 0.0, 0.045), (0.06, 0.05, 0.006)),  # seat
    ((0.0, 0.045, 0.045), (0.06, 0.005, 0.06)),  # back
    ((0.0, 0.0, 0.0), (0.005, 0.005, 0.045)),  # legs
    ((0.055, 0.0, 0.0), (0.005, 0.005, 0.045)),
    ((0.0, 0.045, 0.0), (0.005, 0.005, 0.045)),
    ((0.055, 0.045, 0.0), (0.005, 0.005, 0.045)),
)

#: The preset's occluder position (plate lower-left corner), metres.
TRUE_POSITION = (0.470, 0.570, 0.204)

#: A position that puts any small occluder far outside the light cone
#: between the scene region and the field of view (rays there have
#: x in [0.2, 0.7] at y = 0.5).
FAR_AWAY = (-3.0, 0.5, 0.2)


def small_setup(
    wall: tuple[int, int] = (16, 20),
    scene: tuple[int, int] = (6, 7),
    subsamples: int = 3,
    *,
    parts: Sequence[OccluderPart] | None = None,
    falloff: tuple[float, float] | None = None,
    matlab_vertical_axis: bool = False,
) -> Setup:
    """The nature2019 geometry on small grids, optionally with other occluder parts.

    ``falloff`` is (vertical, horizontal) exponents; ``None`` keeps the preset's.
    """
    s = (
        load_setup("nature2019")
        .with_wall_shape(wall)
        .with_scene_shape(scene)
        .with_subsamples(subsamples)
    )
    if parts is not None:
        s = dataclasses.replace(s, occluder=Occluder(tuple(parts)))
    em = s.emitter
    if falloff is not None:
        em = Emitter(float(falloff[0]), float(falloff[1]), em.matlab_vertical_axis)
    em = dataclasses.replace(em, matlab_vertical_axis=matlab_vertical_axis)
    return dataclasses.replace(s, emitter=em)


def bare_wall(shape: tuple[int, int], *, seed: int = 0) -> np.ndarray:
    """A capture (rows, cols, 3), float32, of a wall without a shadow: Poisson noise
    about 10⁴ photo-electrons per pixel. Its occluder position is not determined."""
    return np.random.default_rng(seed).poisson(1e4, (*shape, 3)).astype(np.float32)


def relative_error(a: np.ndarray, reference: np.ndarray) -> float:
    """max |a − reference| / max |reference| (the issue's kernel-vs-oracle metric)."""
    ref = np.asarray(reference, dtype=np.float64)
    scale = float(np.max(np.abs(ref)))
    assert scale > 0, "reference is identically zero: the comparison would be vacuous"
    return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - ref)) / scale)


# --------------------------------------------------- independent grid formulas


def wall_pixel_centres(setup: Setup) -> tuple[np.ndarray, np.ndarray]:
    """(x, z) of every wall pixel, each shape (rows, cols): row 0 top, col 0 smallest x."""
    rows, cols = setup.wall.shape
    (x0, x1), (z0, z1) = setup.wall.x_range, setup.wall.z_range
    x = x0 + (np.arange(cols) + 0.5) * (x1 - x0) / cols
    z = z1 - (np.arange(rows) + 0.5) * (z1 - z0) / rows
    return np.meshgrid(x, z)


def scene_sample_points(setup: Setup) -> tuple[np.ndarray, np.ndarray]:
    """(x, z) of every sample, each shape (rows, cols, S, S) [patch r, c; sample iz, ix].

    Scene row 0 is the top (largest z), column 0 the largest x; samples are
    the midpoint grid of each patch.
    """
    rows, cols = setup.scene.shape
    s = setup.scene.subsamples
    (x0, x1), (z0, z1) = setup.scene.x_range, setup.scene.z_range
    w, h = (x1 - x0) / cols, (z1 - z0) / rows
    u = (np.arange(s) + 0.5) / s - 0.5
    cx = x1 - (np.arange(cols) + 0.5) * w
    cz = z1 - (np.arange(rows) + 0.5) * h
    px = cx[None, :, None, None] + u[None, None, None, :] * w
    pz = cz[:, None, None, None] + u[None, None, :, None] * h
    return np.broadcast_to(px, (rows, cols, s, s)), np.broadcast_to(pz, (rows, cols, s, s))


def free_transport(setup: Setup) -> np.ndarray:
    """A with nothing in the way, float64 (M, N): D² W H / L · Σ_s μ / r⁴."""
    d = setup.wall.distance
    wx, wz = (a.ravel() for a in wall_pixel_centres(setup))
    px, pz = scene_sample_points(setup)
    n = setup.scene.size
    px = px.reshape(n, -1)
    pz = pz.reshape(n, -1)
    dx = px[None, :, :] - wx[:, None, None]
    wz_mu = wz
    if setup.emitter.matlab_vertical_axis:
        wz_mu = setup.wall.z_range[0] + setup.wall.z_range[1] - wz
    dz = pz[None, :, :] - wz[:, None, None]
    dz_mu = pz[None, :, :] - wz_mu[:, None, None]
    r2 = d * d + dx * dx + dz * dz
    mu = (d / np.sqrt(d * d + dx * dx)) ** setup.emitter.falloff_horizontal * (
        d / np.sqrt(d * d + dz_mu * dz_mu)
    ) ** setup.emitter.falloff_vertical
    area = (setup.scene.x_range[1] - setup.scene.x_range[0]) / setup.scene.shape[1]
    area *= (setup.scene.z_range[1] - setup.scene.z_range[0]) / setup.scene.shape[0]
    return d * d * area / px.shape[1] * np.sum(mu / r2**2, axis=2)


# ------------------------------------------------------------ command line


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    """Run ``python -m periscope ARGS`` and capture its output."""
    return subprocess.run(
        [sys.executable, "-m", "periscope", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=timeout,
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit status 2, one line on stderr naming every needle, and no traceback."""
    err = proc.stderr.strip()
    assert proc.returncode == 2, f"exit {proc.returncode}, stderr: {proc.stderr}"
    assert "Traceback" not in proc.stderr, proc.stderr
    assert err, "no message on stderr"
    assert "\n" not in err, f"message is not one line: {err!r}"
    for needle in needles:
        assert needle.lower() in err.lower(), f"{needle!r} not in {err!r}"
    return err


def honest_capture(
    setup: Setup,
    position: Sequence[float],
    *,
    scene: str = "blobs",
    seed: int = 5,
    lit_outside: bool = False,
    rendered: Setup | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A capture from the honest simulator's own renderer and its window's truth.

    The scene is drawn with seed ``seed`` (dark beyond the window unless
    ``lit_outside``), rendered on ``rendered`` (default ``setup``, another
    one to inject a model error) at 10⁶ photo-electrons without room light,
    its noise drawn with ``seed + 1``.
    """
    from periscope.engine.sim import honest as sh

    render = sh.RenderModel()
    drawn, _ = sh.draw_offset_scene(scene, setup, render, np.random.default_rng(seed))
    if not lit_outside:
        drawn = sh.dark_beyond_window(drawn, setup, render)
    world = setup if rendered is None else rendered
    signal = sh.render_sites(world, position, [drawn], render)[0]
    y, _, _, _ = sh.finish_capture(
        world,
        signal,
        sensor=sh.Sensor(photons=1e6),
        room=sh.RoomLight(level=0.0),
        noise=np.random.default_rng(seed + 1),
    )
    return y, sh.window_truth(drawn, setup, render)
