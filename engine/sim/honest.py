"""Honest simulated captures: what the inversion's model leaves out, put back in.

:func:`simulate_honest` makes one capture of a built-in scene, every random
choice drawn from one case seed (three independent streams of
``numpy.random.SeedSequence(seed).spawn(3)``: the scene's offset, the room
light, the noise). What it adds to the inversion's own model, each with
its formula and values:

Scene finer than the grid, at a random sub-patch offset
    The scene is rendered on its own grid of k × k pixels per reconstruction
    patch (k = ``oversample``, 3), each pixel integrated with t × t point
    samples, t = ⌊S / k⌋ + 1 (S the setup's samples per patch axis): k t > S
    samples per patch axis, at other positions than the inversion's (9
    against 8 for ``nature2019``, 9 against 6 for the second geometry).
    Its content is drawn at q k pixels per patch (q = ``supersample``, 4)
    over the rendered window plus one patch, shifted by (o_x, o_z), each
    drawn uniformly from {0, 1, …, q k − 1}, and area-averaged by q: edges
    land at multiples of 1 / (q k) of a patch, not on patch lines. The
    offset is reported in patches, (o_x, o_z) / (q k).
Light from outside the reconstruction window
    The rendered window is the reconstruction window widened by
    e_c = ⌈0.2 · cols⌉ patches left and right and e_r = ⌈0.2 · rows⌉
    patches above and below (``margin`` = 0.2), drawn with content there
    (the built-in scene spans the whole rendered window). The truth a
    reconstruction is compared with is the rendered scene inside the
    window, area-averaged onto the patch grid (:func:`window_truth`).
Bayer sites sampled off the pixel centre
    Each wall pixel is one RGGB tile of four sensor sites, each at the
    centre of its quarter of the pixel, (∓¼, ±¼) pixel from the centre
    the inversion assumes; a site records its own colour only:
    s_j = (A_j f_c(j))  (A_j the transport to site j, c(j) its colour).
Room light that the cancellation does not remove
    b_j = α s̄ · [κᴸ_c (1 + t_u u + t_v v + c_uu u² + c_vv v² + c_uv u v)
    + β κᵂ_c W(u, v)] / n̄, with u, v ∈ [−1, 1] the site's position across
    the wall (v up), s̄ the mean of s over all sites, W(u, v) =
    exp(−½[((u − u₀)/a_u)² + ((v − v₀)/a_v)²]) a window's soft patch of
    light, n̄ the mean of the bracket over all sites (so that the room
    light's mean is α s̄) and the colours κᴸ = (1.2, 1.0, 0.75) (a warm
    lamp) and κᵂ = (0.85, 1.0, 1.2) (daylight), each of mean 1 before
    use. α = 0.2; per seed: t_u, t_v ~ U(−0.3, 0.3), c_uu, c_vv ~
    U(−0.25, 0.25), c_uv ~ U(−0.15, 0.15), u₀ ~ U(−1.5, 1.5), v₀ ~
    U(0, 1.5), a_u, a_v ~ U(0.5, 1.0), β ~ U(0.3, 0.8). Only the plane
    1 + t_u u + t_v v is what the vertical difference and the projector
    onto planes (:func:`~periscope.engine.inverse.normal.background_model`)
    cancel; the curvature, the window and the colour that varies across
    the wall are left in the data.
Shot noise, read noise, quantization
    g = N_pe / max_j(s_j + b_j) electrons per signal unit (N_pe =
    ``photons``, 1e6 or 1e5 photo-electrons at the brightest site),
    e = 2^bits − 1 − black the usable range, ε = N_pe / (h e) electrons
    per data number (h = 0.85: the brightest site at 85 % of full scale),
    n_j = Poisson(g (s_j + b_j)) + Normal(0, (r ε)²) electrons (r = 2 DN
    read noise) and DN_j = clip(round(n_j / ε) + black, 0, 2^bits − 1):
    integers, 14-bit with black 512 or 12-bit with black 128.
Demosaicing
    The mosaic goes through the pipeline's own raw path,
    :func:`~periscope.engine.capture.cfa.bayer_planes` (R, the mean of the
    two greens, B, each minus black: one colour pixel per tile, as the
    paper did): the planes are the wall grid, in data numbers.

Functions here render and return arrays; they never run the inversion.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from periscope.engine.arrays import resize_area
from periscope.engine.capture.cfa import bayer_planes
from periscope.engine.errors import InputError
from periscope.engine.inverse.normal import background_model
from periscope.engine.localize.margin import margin_patches
from periscope.engine.model.setup import Setup, check_occluder_position
from periscope.engine.model.transport import TransportModel
from periscope.engine.sim.scenes import builtin_scene

#: Colour of each site of the RGGB tile, (row, column) in the tile → channel.
RGGB_SITES: tuple[tuple[int, int, int], ...] = ((0, 0, 0), (0, 1, 1), (1, 0, 1), (1, 1, 2))

#: Colours of the room light's lamp and window parts (normalized to mean 1 when used).
LAMP_COLOUR: tuple[float, float, float] = (1.2, 1.0, 0.75)
WINDOW_COLOUR: tuple[float, float, float] = (0.85, 1.0, 1.2)

#: Largest transport block the renderer holds at once, bytes.
BLOCK_BYTES = 256 * 1024**2


@dataclass(frozen=True)
class RenderModel:
    """How finely and how widely the scene is rendered (module docstring).

    Attributes
    ----------
    oversample : int
        k, scene pixels per reconstruction-patch axis (at least 3).
    margin : float
        The rendered window's widening on each side, fraction of the
        window's patches (rounded up to whole patches).
    supersample : int
        q, drawing pixels per scene pixel axis: the offset's resolution is
        1 / (q k) patch.
    """

    oversample: int = 3
    margin: float = 0.2
    supersample: int = 4


@dataclass(frozen=True)
class Sensor:
    """The camera: photo-electrons, read noise, bit depth (module docstring).

    Attributes
    ----------
    photons : float
        Photo-electrons at the brightest site (expected value).
    bits : int
        ADC bit depth (data numbers 0 … 2^bits − 1).
    black : int
        Black level, data numbers.
    read_noise_dn : float
        Read-noise standard deviation, data numbers.
    headroom : float
        The brightest site's expected level, fraction of the range above black.
    """

    photons: float = 1e6
    bits: int = 14
    black: int = 512
    read_noise_dn: float = 2.0
    headroom: float = 0.85

    @property
    def white(self) -> int:
        """The largest data number, 2^bits − 1."""
        return 2**self.bits - 1

    @property
    def electrons_per_dn(self) -> float:
        """ε = N_pe / (h (2^bits − 1 − black)), electrons per data number."""
        return self.photons / (self.headroom * (self.white - self.black))


@dataclass(frozen=True)
class RoomLight:
    """The room light's shape and colour (module docstring); draw one with :meth:`draw`.

    Attributes
    ----------
    level : float
        α, the room light's mean over the mean direct signal.
    tilt : (float, float)
        t_u, t_v.
    curvature : (float, float, float)
        c_uu, c_vv, c_uv.
    window_centre, window_size : (float, float)
        (u₀, v₀) and (a_u, a_v) of the window's patch of light.
    window_strength : float
        β.
    """

    level: float = 0.2
    tilt: tuple[float, float] = (0.0, 0.0)
    curvature: tuple[float, float, float] = (0.0, 0.0, 0.0)
    window_centre: tuple[float, float] = (0.0, 1.0)
    window_size: tuple[float, float] = (0.7, 0.7)
    window_strength: float = 0.0

    @classmethod
    def draw(cls, rng: np.random.Generator, *, level: float = 0.2) -> RoomLight:
        """A room light with the module docstring's random shape."""
        return cls(
            level=level,
            tilt=(float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.3, 0.3))),
            curvature=(
                float(rng.uniform(-0.25, 0.25)),
                float(rng.uniform(-0.25, 0.25)),
                float(rng.uniform(-0.15, 0.15)),
            ),
            window_centre=(float(rng.uniform(-1.5, 1.5)), float(rng.uniform(0.0, 1.5))),
            window_size=(float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.5, 1.0))),
            window_strength=float(rng.uniform(0.3, 0.8)),
        )

    def shape_at(self, u: NDArray, v: NDArray) -> NDArray[np.float64]:
        """The bracket of the module docstring per channel, shape (*u.shape, 3), unnormalized."""
        lamp = np.asarray(LAMP_COLOUR) / np.mean(LAMP_COLOUR)
        window = np.asarray(WINDOW_COLOUR) / np.mean(WINDOW_COLOUR)
        (tu, tv), (cuu, cvv, cuv) = self.tilt, self.curvature
        smooth = 1.0 + tu * u + tv * v + cuu * u**2 + cvv * v**2 + cuv * u * v
        (u0, v0), (au, av) = self.window_centre, self.window_size
        blob = np.exp(-0.5 * (((u - u0) / au) ** 2 + ((v - v0) / av) ** 2))
        return smooth[..., None] * lamp + self.window_strength * blob[..., None] * window


def site_coordinates(setup: Setup) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(u, v) of every sensor site, each (2 rows, 2 cols), in [−1, 1] across the wall.

    Mosaic row 2i + d is the upper (d = 0) or lower half of wall row i (row 0
    the top); mosaic column 2j + d the left (d = 0) or right half of column j.
    """
    rows, cols = setup.wall.shape
    u = (np.arange(2 * cols) + 0.5) / cols - 1.0
    v = 1.0 - (np.arange(2 * rows) + 0.5) / rows
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return uu, vv


def room_light_mosaic(setup: Setup, light: RoomLight, mean_signal: float) -> NDArray[np.float64]:
    """b_j at every site (its own colour), (2 rows, 2 cols), mean α · ``mean_signal``."""
    u, v = site_coordinates(setup)
    full = light.shape_at(u, v)
    out = np.empty(u.shape)
    for dr, dc, c in RGGB_SITES:
        out[dr::2, dc::2] = full[dr::2, dc::2, c]
    return light.level * mean_signal * out / out.mean()


def room_light_planes(setup: Setup, light: RoomLight) -> NDArray[np.float64]:
    """The room light's shape at the wall pixels' centres, (rows, cols, 3) (diagnostics)."""
    rows, cols = setup.wall.shape
    u = (np.arange(cols) + 0.5) * 2.0 / cols - 1.0
    v = 1.0 - (np.arange(rows) + 0.5) * 2.0 / rows
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return light.shape_at(uu, vv)


def margins(setup: Setup, render: RenderModel) -> tuple[int, int]:
    """(e_r, e_c): patches added above and below, and left and right, of the window."""
    m = margin_patches(setup.scene.shape, render.margin)
    return m.rows, m.cols


def rendered_setup(setup: Setup, render: RenderModel) -> Setup:
    """The setup whose scene grid is the rendered one: widened by :func:`margins`,
    k × k pixels per patch, ⌊S / k⌋ + 1 samples per pixel axis."""
    k = render.oversample
    if k < 3:
        raise InputError(f"oversample must be at least 3 pixels per patch axis, got {k}")
    if render.supersample < 1 or render.margin < 0:
        raise InputError("supersample must be at least 1 and margin not negative")
    wide = setup.with_scene_margin(*margins(setup, render))
    rows, cols = wide.scene.shape
    return wide.with_scene_shape((k * rows, k * cols)).with_subsamples(
        setup.scene.subsamples // k + 1
    )


def draw_offset_scene(
    name: str, setup: Setup, render: RenderModel, rng: np.random.Generator
) -> tuple[NDArray[np.float64], tuple[float, float]]:
    """Built-in scene ``name`` on the rendered grid at a random sub-patch offset.

    Returns
    -------
    scene : ndarray, (k (rows + 2 e_r), k (cols + 2 e_c), 3)
        Linear radiance in scene-image orientation.
    offset : (float, float)
        (o_x, o_z) of the module docstring, in patches.
    """
    k, q = render.oversample, render.supersample
    rows, cols = rendered_setup(setup, render).scene.shape
    ox, oz = (int(v) for v in rng.integers(0, q * k, size=2))
    drawn = builtin_scene(name, (q * (rows + k), q * (cols + k)))
    crop = drawn[oz : oz + q * rows, ox : ox + q * cols]
    return resize_area(crop, (rows, cols)), (ox / (q * k), oz / (q * k))


def _window(setup: Setup, render: RenderModel) -> tuple[slice, slice]:
    """The reconstruction window's rows and columns in the rendered scene."""
    k = render.oversample
    er, ec = margins(setup, render)
    rows, cols = setup.scene.shape
    return slice(k * er, k * (er + rows)), slice(k * ec, k * (ec + cols))


def window_truth(scene: NDArray, setup: Setup, render: RenderModel) -> NDArray[np.float64]:
    """The rendered scene inside the reconstruction window, area-averaged to its patches."""
    inside = np.asarray(scene, dtype=np.float64)[_window(setup, render)]
    return resize_area(inside, setup.scene.shape)


def dark_beyond_window(scene: NDArray, setup: Setup, render: RenderModel) -> NDArray[np.float64]:
    """The rendered scene with no light beyond the reconstruction window (a control)."""
    window = _window(setup, render)
    inside = np.zeros_like(scene, dtype=np.float64)
    inside[window] = scene[window]
    return inside


def site_setups(setup: Setup) -> list[tuple[int, int, int, Setup]]:
    """(tile row, tile column, channel, setup whose wall pixels are that site) per site."""
    wall = setup.wall
    width = (wall.x_range[1] - wall.x_range[0]) / wall.shape[1]
    height = (wall.z_range[1] - wall.z_range[0]) / wall.shape[0]
    out = []
    for dr, dc, c in RGGB_SITES:
        fx, fz = (-0.25 if dc == 0 else 0.25) * width, (0.25 if dr == 0 else -0.25) * height
        shifted = dataclasses.replace(
            wall,
            x_range=(wall.x_range[0] + fx, wall.x_range[1] + fx),
            z_range=(wall.z_range[0] + fz, wall.z_range[1] + fz),
        )
        out.append((dr, dc, c, dataclasses.replace(setup, wall=shifted)))
    return out


def render_sites(
    setup: Setup,
    position: Sequence[float],
    scenes: Sequence[NDArray],
    render: RenderModel,
    *,
    block_bytes: int = BLOCK_BYTES,
) -> NDArray[np.float64]:
    """The direct light s_j at every sensor site for each scene, (n, 2 rows, 2 cols).

    Parameters
    ----------
    setup : Setup
        The reconstruction's setup (the rendered grid is derived from it).
    position : (x, y, z)
        The occluder's anchor, metres.
    scenes : sequence of ndarray
        Scenes on the rendered grid (:func:`draw_offset_scene`).
    render : RenderModel
    block_bytes : int
        The transport is computed in blocks of scene rows of at most this
        many bytes (M × block pixels, float32) and multiplied at once.
    """
    check_occluder_position(setup, position)
    fine = rendered_setup(setup, render)
    rows_f, cols_f = fine.scene.shape
    stack = np.stack([np.asarray(s, dtype=np.float32) for s in scenes])
    if stack.shape[1:] != (rows_f, cols_f, 3):
        raise InputError(f"scenes have shape {stack.shape[1:]}, expected {(rows_f, cols_f, 3)}")
    m = setup.wall.size
    per_block = max(1, block_bytes // (4 * m * cols_f))
    height = fine.scene.patch_height
    top = fine.scene.z_range[1]
    rows, cols = setup.wall.shape
    out = np.zeros((len(scenes), 2 * rows, 2 * cols))
    for dr, dc, c, site in site_setups(fine):
        acc = np.zeros((m, len(scenes)))
        for r0 in range(0, rows_f, per_block):
            r1 = min(r0 + per_block, rows_f)
            strip = dataclasses.replace(
                site.scene, z_range=(top - r1 * height, top - r0 * height), shape=(r1 - r0, cols_f)
            )
            a = TransportModel(dataclasses.replace(site, scene=strip)).matrix(position)
            values = stack[:, r0:r1, :, c].reshape(len(scenes), -1).T
            acc += a @ values
        out[:, dr::2, dc::2] = acc.T.reshape(len(scenes), rows, cols)
    return out


def expose(signal: NDArray, sensor: Sensor, rng: np.random.Generator) -> NDArray[np.uint16]:
    """The mosaic's data numbers for the noiseless site signal (module docstring)."""
    s = np.asarray(signal, dtype=np.float64)
    peak = float(s.max())
    if not peak > 0 or sensor.photons <= 0:
        raise InputError("the capture is black, or photons is not positive")
    if not 8 <= sensor.bits <= 16 or not 0 <= sensor.black < sensor.white:
        raise InputError("bits must be 8 to 16 and black within the range")
    gain = sensor.photons / peak
    eps = sensor.electrons_per_dn
    electrons = rng.poisson(s * gain).astype(np.float64)
    electrons += rng.normal(0.0, sensor.read_noise_dn * eps, size=s.shape)
    dn = np.clip(np.round(electrons / eps) + sensor.black, 0, sensor.white)
    return dn.astype(np.uint16)


def demosaic(mosaic: NDArray, sensor: Sensor) -> tuple[NDArray[np.float64], float]:
    """The pipeline's RGGB superpixels minus black (data numbers) and the saturated fraction."""
    planes, saturated = bayer_planes(
        mosaic, "RGGB", black=(sensor.black,) * 4, white=(sensor.white,) * 4
    )
    frac = 0.0 if saturated is None else float(saturated.mean())
    return planes.astype(np.float64), frac


@dataclass
class HonestCapture:
    """One capture of :func:`simulate_honest`.

    Attributes
    ----------
    planes : ndarray, (rows, cols, 3), float64
        The demosaiced capture, data numbers above black: what the job gets.
    mosaic : ndarray, (2 rows, 2 cols), uint16
        The raw RGGB mosaic.
    truth : ndarray, (scene rows, scene cols, 3)
        The scene inside the window on the patch grid (:func:`window_truth`).
    offset : (float, float)
        The scene's sub-patch offset (x, z), patches.
    room : RoomLight
    room_residual : float
        ‖P D_v b‖ / ‖P D_v s‖ over the three channels of the wall pixels'
        centres (b the room light, s the direct light at the sites,
        demosaiced without noise): the part of the room light the
        cancellation leaves, against the part of the signal it keeps.
    saturated : float
        Fraction of saturated colour pixels.
    """

    planes: NDArray[np.float64]
    mosaic: NDArray[np.uint16]
    truth: NDArray[np.float64]
    offset: tuple[float, float]
    room: RoomLight
    room_residual: float
    saturated: float


def case_streams(seed: int) -> tuple[np.random.Generator, ...]:
    """The three generators (offset, room light, noise) of one case seed."""
    return tuple(np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))


def superpixels(site_values: NDArray) -> NDArray[np.float64]:
    """A (2 rows, 2 cols) site array as RGGB superpixels, (rows, cols, 3), no black."""
    s = np.asarray(site_values, dtype=np.float64)
    return np.stack([s[0::2, 0::2], 0.5 * (s[0::2, 1::2] + s[1::2, 0::2]), s[1::2, 1::2]], -1)


def finish_capture(
    setup: Setup,
    direct: NDArray,
    *,
    sensor: Sensor,
    room: RoomLight,
    noise: np.random.Generator,
) -> tuple[NDArray[np.float64], NDArray[np.uint16], float, float]:
    """Room light, exposure and demosaicing of one site signal ``direct`` (2 rows, 2 cols).

    Returns the planes, the mosaic, the room light's residual fraction
    (:class:`HonestCapture`) and the saturated fraction.
    """
    direct = np.asarray(direct, dtype=np.float64)
    light = room_light_mosaic(setup, room, float(direct.mean()))
    mosaic = expose(direct + light, sensor, noise)
    planes, saturated = demosaic(mosaic, sensor)
    shape = setup.wall.shape
    kept = background_model(superpixels(direct).reshape(-1, 3), shape, difference=True)
    left = background_model(superpixels(light).reshape(-1, 3), shape, difference=True)
    residual = float(np.linalg.norm(left) / max(float(np.linalg.norm(kept)), 1e-300))
    return planes, mosaic, residual, saturated


def simulate_honest(
    setup: Setup,
    scene: str,
    position: Sequence[float],
    *,
    seed: int,
    sensor: Sensor | None = None,
    render: RenderModel | None = None,
    room_level: float = 0.2,
) -> HonestCapture:
    """One honest capture of built-in ``scene`` with the occluder at ``position``.

    Deterministic in ``seed`` (:func:`case_streams`). For many scenes at one
    position, draw them with :func:`draw_offset_scene`, render them together
    with :func:`render_sites` and finish each with :func:`finish_capture`
    (what the benchmark does; the same capture, up to rounding).
    """
    sensor = sensor or Sensor()
    render = render or RenderModel()
    offset_rng, room_rng, noise_rng = case_streams(seed)
    drawn, offset = draw_offset_scene(scene, setup, render, offset_rng)
    direct = render_sites(setup, position, [drawn], render)[0]
    room = RoomLight.draw(room_rng, level=room_level)
    planes, mosaic, residual, saturated = finish_capture(
        setup, direct, sensor=sensor, room=room, noise=noise_rng
    )
    return HonestCapture(
        planes=planes,
        mosaic=mosaic,
        truth=window_truth(drawn, setup, render),
        offset=offset,
        room=room,
        room_residual=residual,
        saturated=saturated,
    )
