"""Hidden-scene reconstruction: the TV solver, accuracy on simulated captures, λ, the ensemble.

The accuracy tests use a small version of the paper's geometry (the
``nature2019`` preset with a 32 × 32 wall grid, an 8 × 10 scene grid and
4 × 4 point samples per patch) and captures simulated with the simulator's
finer model (2× the samples per patch axis: no inverse crime), Poisson
noise at 1e6 photo-electrons at the brightest pixel and a smooth ambient
light with a tilt.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TRUE_POSITION, small_setup
from periscope.engine.errors import InputError
from periscope.engine.inverse.ensemble import (
    image_shift,
    shift_image,
    shifted_position,
    translate_image,
    trimmed_mean,
)
from periscope.engine.inverse.normal import (
    NormalSystem,
    back_project,
    background_gram,
    background_model,
    gram_matrix,
    largest_eigenvalue,
)
from periscope.engine.inverse.operators import total_variation
from periscope.engine.inverse.reconstruct import reconstruct_scene, to_display
from periscope.engine.inverse.tv import prox_tv_nonneg, solve_tv_normal
from periscope.engine.model.setup import Setup
from periscope.engine.model.transport import TransportModel
from periscope.engine.report import psnr
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import CaptureModel, fine_transport, simulate_capture
from scipy.optimize import nnls
from skimage.restoration import denoise_tv_chambolle

# ==================================================================== TV solver
#
# solve_tv_normal minimizes gᵀGg − 2hᵀg + λ TV(g). With G = I and h = z that is
# ‖g − z‖² + λ TV(g) − ‖z‖², i.e. twice ½‖g − z‖² + (λ/2) TV(g): the problem
# scikit-image's denoise_tv_chambolle solves with weight = λ/2 (its objective
# is ½‖u − f‖² + weight·TV(u), forward differences, Neumann boundary,
# isotropic — the same TV as ours).


def _noisy_square(shape=(12, 15), seed=0, offset=0.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = np.zeros(shape)
    z[3:9, 4:11] = 1.0
    return z + offset + 0.3 * rng.standard_normal(shape)


def _denoise_objective(f: np.ndarray, z: np.ndarray, tau: float) -> float:
    """½‖f − z‖² + τ TV(f)."""
    return 0.5 * float(np.sum((f - z) ** 2)) + tau * total_variation(f)


@pytest.mark.parametrize("tau", [0.05, 0.2, 0.6])
def test_tv_denoising_matches_scikit_image(tau: float) -> None:
    z = _noisy_square()
    ours = solve_tv_normal(np.eye(z.size), z.ravel(), 2 * tau, z.shape, nonneg=False)
    assert ours.converged
    f = ours.images[:, :, 0]
    reference = denoise_tv_chambolle(z, weight=tau, eps=1e-10, max_num_iter=5000)
    e_ours, e_ref = _denoise_objective(f, z, tau), _denoise_objective(reference, z, tau)
    # same minimum (relative 1e-4 with the default stopping rule), and the images agree
    assert e_ours <= e_ref * (1 + 1e-4), (e_ours, e_ref)
    assert abs(e_ours - e_ref) <= 1e-4 * e_ref
    assert np.max(np.abs(f - reference)) < 0.02
    # the factor convention matters: the wrong weights give clearly different minima
    for wrong in (tau / 2, 2 * tau):
        other = denoise_tv_chambolle(z, weight=wrong, eps=1e-10, max_num_iter=5000)
        assert np.max(np.abs(f - other)) > 5 * np.max(np.abs(f - reference))


def test_tv_prox_matches_scikit_image() -> None:
    """prox_tv_nonneg(z, τ) without the bound is argmin ½‖f − z‖² + τ TV(f)."""
    z = _noisy_square(seed=1)
    tau = 0.25
    f, dual = prox_tv_nonneg(z, tau, n_iter=3000, nonneg=False)
    assert dual.shape == (2, *z.shape)
    reference = denoise_tv_chambolle(z, weight=tau, eps=1e-10, max_num_iter=5000)
    assert _denoise_objective(f, z, tau) <= _denoise_objective(reference, z, tau) * (1 + 1e-6)
    np.testing.assert_allclose(f, reference, atol=2e-3)


def _objective(g, gram, h, lam, shape) -> float:
    return float(g @ gram @ g - 2 * h @ g + lam * total_variation(g.reshape(shape)))


def _random_problem(shape=(6, 7), m=120, seed=0):
    """A well-conditioned B (m × N) and data d of a blocky image, so that FISTA converges fast."""
    rng = np.random.default_rng(seed)
    n = shape[0] * shape[1]
    b = rng.standard_normal((m, n)) / np.sqrt(m)
    truth = np.zeros(shape)
    truth[1:4, 2:6] = 1.0
    d = b @ truth.ravel() + 0.2 * rng.standard_normal(m)
    return b, d


@pytest.mark.parametrize("nonneg", [False, True])
def test_tv_solution_beats_its_perturbations(nonneg: bool) -> None:
    """A convex objective: the solution is no worse than any nearby (feasible) point."""
    shape = (6, 7)
    b, d = _random_problem(shape)
    gram, h, lam = b.T @ b, b.T @ d, 0.02
    res = solve_tv_normal(gram, h, lam, shape, nonneg=nonneg, max_iter=2000, tol=1e-9)
    assert res.converged
    g = res.images.reshape(-1)
    if nonneg:
        assert g.min() >= 0.0 and np.any(g == 0.0), "the bound should be active somewhere"
    e0 = _objective(g, gram, h, lam, shape)
    rng = np.random.default_rng(7)
    for scale in (1e-1, 1e-2, 1e-3):
        for _ in range(20):
            q = g + scale * rng.standard_normal(g.shape)
            if nonneg:
                q = np.maximum(q, 0.0)
            assert e0 <= _objective(q, gram, h, lam, shape) + 1e-7 * abs(e0)


def test_tv_denoising_with_the_bound_respects_it() -> None:
    z = _noisy_square(seed=2, offset=-0.4)  # many negative pixels
    assert (z < 0).mean() > 0.3
    tau = 0.1
    res = solve_tv_normal(np.eye(z.size), z.ravel(), 2 * tau, z.shape, nonneg=True)
    f = res.images[:, :, 0]
    assert f.min() >= 0.0
    # and it is the constrained minimum: not worse than the projected unconstrained one
    free = denoise_tv_chambolle(z, weight=tau, eps=1e-10, max_num_iter=5000)
    assert _denoise_objective(f, z, tau) <= _denoise_objective(np.maximum(free, 0), z, tau) + 1e-6


def test_tv_without_regularization_is_least_squares_and_nnls() -> None:
    shape = (4, 5)
    b, d = _random_problem(shape, m=80, seed=3)
    gram, h = b.T @ b, b.T @ d
    free = solve_tv_normal(gram, h, 0.0, shape, nonneg=False, max_iter=2000, tol=1e-12)
    np.testing.assert_allclose(free.images.ravel(), np.linalg.solve(gram, h), atol=1e-6)
    bounded = solve_tv_normal(gram, h, 0.0, shape, nonneg=True, max_iter=2000, tol=1e-12)
    reference, _ = nnls(b, d)
    assert np.any(reference == 0.0), "the test problem should have active bounds"
    np.testing.assert_allclose(bounded.images.ravel(), reference, atol=1e-6)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("layout", ["C", "F", "strided"])
def test_gram_matrix_is_the_symmetric_product(dtype: type, layout: str) -> None:
    rng = np.random.default_rng(11)
    b = rng.standard_normal((300, 40)).astype(dtype)
    b = {"C": b, "F": np.asfortranarray(b), "strided": b[::2, ::2]}[layout]
    gram = gram_matrix(b)
    reference = b.astype(np.float64).T @ b.astype(np.float64)
    assert gram.dtype == np.float64 and gram.shape == reference.shape
    np.testing.assert_array_equal(gram, gram.T)
    tol = 1e-5 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(gram, reference, rtol=0, atol=tol * np.abs(reference).max())


@pytest.mark.parametrize("difference", [True, False])
def test_background_gram_and_back_projection_equal_the_formed_products(difference: bool) -> None:
    """BᵀB as CᵀC minus its plane part, and Bᵀd as Aᵀ(D_vᵀd), equal them with B formed."""
    setup = small_setup(wall=(16, 20), scene=(6, 7), subsamples=2)
    a = TransportModel(setup).matrix(TRUE_POSITION)  # float32, as the search gets it
    b = background_model(a.astype(np.float64), setup.wall.shape, difference=difference)
    reference = b.T @ b
    gram = background_gram(a, setup.wall.shape, difference=difference)
    assert gram.dtype == np.float64
    np.testing.assert_allclose(gram, reference, rtol=0, atol=1e-5 * np.abs(reference).max())
    rng = np.random.default_rng(21)
    y = rng.random((setup.wall.size, 3)) + 2.0  # positive, like a photo: mostly plane
    d = background_model(y, setup.wall.shape, difference=difference)
    rhs = a.astype(np.float64).T @ back_project(d, setup.wall.shape, difference=difference)
    np.testing.assert_allclose(rhs, b.T @ d, rtol=0, atol=1e-5 * np.abs(b.T @ d).max())


def test_largest_eigenvalue_warm_start_agrees_with_eigh() -> None:
    rng = np.random.default_rng(12)
    b = rng.standard_normal((200, 30))
    gram = b.T @ b
    exact = float(np.linalg.eigvalsh(gram)[-1])
    assert largest_eigenvalue(gram, 300) == pytest.approx(exact, rel=1e-8)
    start = np.ones(30)
    cold = largest_eigenvalue(gram, 300, start=start, rtol=1e-12)
    assert cold == pytest.approx(exact, rel=1e-8)
    # a nearby matrix, warm-started from the last vector, converges in a few steps
    near = gram + 1e-3 * np.diag(rng.random(30))
    warm = largest_eigenvalue(near, 6, start=start)
    assert warm == pytest.approx(float(np.linalg.eigvalsh(near)[-1]), rel=1e-6)


def test_normal_system_warm_started_sigma1_and_single_precision_gram() -> None:
    """σ₁ from a carried eigenvector equals the full spectrum's; gram32 is G in float32, once."""
    setup = small_setup(wall=(16, 20), scene=(6, 7), subsamples=2)
    model = TransportModel(setup)
    a0, a1 = model.matrices([TRUE_POSITION, np.add(TRUE_POSITION, (0.002, 0.0, 0.001))])
    top = np.ones(setup.scene.size)
    NormalSystem.build(a0, setup.wall.shape, spectrum=False, top=top)
    assert np.linalg.norm(top) == pytest.approx(1.0)
    warm = NormalSystem.build(a1, setup.wall.shape, spectrum=False, top=top)
    full = NormalSystem.build(a1, setup.wall.shape)
    assert warm.sigma1 == pytest.approx(full.sigma1, rel=1e-6)
    np.testing.assert_allclose(warm.gram, full.gram, rtol=1e-5, atol=1e-9)
    g32 = full.gram32
    assert g32.dtype == np.float32 and full.gram32 is g32
    np.testing.assert_array_equal(g32, full.gram.astype(np.float32))


def test_tv_batched_columns_equal_separate_solves() -> None:
    shape = (6, 7)
    b, d0 = _random_problem(shape, seed=4)
    rng = np.random.default_rng(5)
    d = np.stack([d0, d0 + 0.1 * rng.standard_normal(d0.shape), 2 * d0], axis=1)
    gram, h = b.T @ b, b.T @ d
    lam = np.array([0.002, 0.02, 0.2])
    # a fixed number of iterations: the batch must be column-wise identical
    batch = solve_tv_normal(gram, h, lam, shape, max_iter=150, tol=0.0)
    assert batch.images.shape == (*shape, 3) and batch.iterations == 150
    for k in range(3):
        single = solve_tv_normal(gram, h[:, k], lam[k], shape, max_iter=150, tol=0.0)
        np.testing.assert_allclose(batch.images[:, :, k], single.images[:, :, 0], atol=1e-12)
    # with the stopping rule the batch runs until every column converged: still the same minima
    batch = solve_tv_normal(gram, h, lam, shape, max_iter=1000, tol=1e-7)
    for k in range(3):
        single = solve_tv_normal(gram, h[:, k], lam[k], shape, max_iter=1000, tol=1e-7)
        np.testing.assert_allclose(batch.images[:, :, k], single.images[:, :, 0], atol=1e-4)


# ============================================================ simulated captures

SCENES = ("bars", "letters", "mushroom", "blobs")
PHOTONS = 1e6
SEED = 0

#: PSNR (dB) each built-in scene must reach with the automatic λ at 1e6
#: photo-electrons and 20 % ambient light on the small configuration. Measured
#: when written (seed 0): bars 12.0, letters 21.05, mushroom 16.9, blobs 19.4
#: (over seeds 0–7: 12.0–12.4, 20.5–21.1, 15.9–17.4, 18.8–19.8); the floors
#: leave about 1 dB below the worst seed for solver changes. (The issue's
#: 18.7–31 dB are for full-size natural images; an 8 × 10 grid seen through
#: 4 × 4 samples per patch is not comparable, the ceiling here is set by the
#: quadrature mismatch: with the inversion's own model the same solver
#: reaches > 100 dB without noise.)
PSNR_FLOOR = {"bars": 11.0, "letters": 19.0, "mushroom": 15.0, "blobs": 17.5}


class Bench:
    """The small configuration, its transport matrices and cached captures."""

    def __init__(self) -> None:
        self.setup: Setup = small_setup(wall=(32, 32), scene=(8, 10), subsamples=4)
        self.a = TransportModel(self.setup).matrix(TRUE_POSITION).astype(np.float64)
        self.system = NormalSystem.build(self.a, self.setup.wall.shape)
        self.model = CaptureModel(photons=PHOTONS, ambient=0.2)
        self.fine = fine_transport(self.setup, TRUE_POSITION, self.model)
        self._cache: dict = {}

    def truth(self, name: str) -> np.ndarray:
        return builtin_scene(name, self.setup.scene.shape)

    def capture(self, name: str, *, ambient: float = 0.2, tilt=(0.3, -0.2), photons=PHOTONS):
        key = (name, ambient, tuple(tilt), photons)
        if key not in self._cache:
            model = CaptureModel(photons=photons, ambient=ambient, ambient_tilt=tuple(tilt))
            self._cache[key] = simulate_capture(
                self.setup,
                self.truth(name),
                TRUE_POSITION,
                model=model,
                seed=SEED,
                transport=self.fine,
            )
        return self._cache[key]

    def reconstruct(self, name: str, **kw):
        key = ("rec", name, tuple(sorted(kw.items())))
        if key not in self._cache:
            lam = kw.pop("lam", None)
            y = self.capture(name, **kw)
            self._cache[key] = reconstruct_scene(
                self.system, y, scene_shape=self.setup.scene.shape, lam=lam
            )
        return self._cache[key]


@pytest.fixture(scope="module")
def bench() -> Bench:
    return Bench()


def test_simulated_capture_is_not_an_inverse_crime(bench: Bench) -> None:
    """The simulator's transport differs from the inversion's (finer sampling)."""
    assert bench.fine.shape == bench.a.shape
    rel = np.abs(bench.fine - bench.a).max() / bench.a.max()
    assert rel > 1e-3


@pytest.mark.parametrize("name", SCENES)
def test_reconstruction_psnr_at_1e6_photons_20_percent_ambient(bench: Bench, name: str) -> None:
    rec = bench.reconstruct(name)
    truth = bench.truth(name)
    assert rec.image.shape == truth.shape
    assert rec.image.min() >= 0.0
    value = psnr(rec.image, truth)
    print(f"{name}: PSNR {value:.2f} dB, auto lambda {rec.lam}")
    assert value >= PSNR_FLOOR[name], f"{name}: PSNR {value:.2f} dB < {PSNR_FLOOR[name]} dB"
    # and better than the least-squares start it is supposed to improve on
    y = bench.capture(name)
    start = []
    for c in range(3):
        data = bench.system.channel(y[:, :, c])
        start.append(data.scale * bench.system.least_squares(data)[0])
    ls = np.stack(start, axis=-1).reshape(truth.shape)
    assert value > psnr(np.maximum(ls, 0.0), truth)


#: λ of the reference sweep: 4 per decade over 1e-6 … 1, independent of the
#: grid the automatic rule searches, so that a rule whose grid misses the
#: best region fails too.
SWEEP = np.logspace(-6, 0, 25)


def _sweep_psnr(bench: Bench, name: str) -> tuple[np.ndarray, np.ndarray]:
    """PSNR of the reconstruction at every λ of SWEEP (one λ for all channels).

    All (channel, λ) problems are solved as one batch of the same normalized
    problem ``reconstruct_scene`` solves; one λ is checked against
    ``reconstruct_scene`` itself so that this helper cannot drift from it.
    """
    y = bench.capture(name)
    shape = bench.setup.scene.shape
    data = [bench.system.channel(y[:, :, c]) for c in range(3)]
    rhs = np.repeat(np.stack([d.rhs for d in data], axis=1), SWEEP.size, axis=1)
    res = solve_tv_normal(
        bench.system.gram, rhs, np.tile(SWEEP, 3), shape, lipschitz=2.0, max_iter=500, tol=1e-6
    )
    scales = np.array([d.scale for d in data])
    images = res.images.reshape(*shape, 3, SWEEP.size) * scales[None, None, :, None]
    truth = bench.truth(name)
    values = np.array([psnr(images[..., i], truth) for i in range(SWEEP.size)])
    i = int(np.argmax(values))
    check = reconstruct_scene(bench.system, y, scene_shape=shape, lam=float(SWEEP[i]))
    assert psnr(check.image, truth) == pytest.approx(values[i], abs=0.1)
    return SWEEP, values


#: λ rule "R ≤ R_LS + 0.3 N σ̂²". With the point-sampled model it missed on
#: blobs (auto λ 0.0056 → 19.4 dB, best 0.018 → 21.1 dB); with the exact-area
#: visibility kernel the model error that pushed it too small is gone and all
#: four scenes are within 1 dB (seed 0: blobs 28.71 vs 28.97 dB).
@pytest.mark.parametrize("name", ["letters", "blobs"])
def test_lambda_bisection_picks_what_the_full_sweep_picks(bench: Bench, name: str) -> None:
    """The largest grid λ meeting the target, found by bisection = found by solving all."""
    from periscope.engine.inverse.reconstruct import LAMBDA_GRID, discrepancy_lambda

    y = bench.capture(name)
    data = [bench.system.channel(y[:, :, c]) for c in range(3)]
    shape = bench.setup.scene.shape
    lams, _, infos = discrepancy_lambda(bench.system, data, shape)
    assert all(len(info["lambda"]) <= 5 for info in infos)  # ⌈log2(24)⌉ solves, not 23
    grid = np.sort(LAMBDA_GRID)
    rhs = np.stack([d.rhs for d in data], axis=1)
    for c, d in enumerate(data):
        full = solve_tv_normal(
            bench.system.gram,
            np.repeat(rhs[:, c : c + 1], grid.size, axis=1),
            grid,
            shape,
            lipschitz=2.0,
            nonneg=True,
            max_iter=2000,
            tol=1e-7,
        )
        res = np.array([bench.system.residual(full.images[:, :, i], d) for i in range(grid.size)])
        ok = np.nonzero(res <= infos[c]["target"])[0]
        expected = grid[ok[-1]] if ok.size else grid[0]
        # the bisection's residuals are from looser solves: allow one grid step
        assert abs(np.log10(lams[c] / expected)) <= 0.26, (c, lams[c], expected)


@pytest.mark.parametrize("name", SCENES)
def test_automatic_lambda_within_1_db_of_the_best_of_a_sweep(bench: Bench, name: str) -> None:
    rec = bench.reconstruct(name)
    auto = psnr(rec.image, bench.truth(name))
    lams, values = _sweep_psnr(bench, name)
    best = int(np.argmax(values))
    print(
        f"{name}: auto lambda {[f'{v:.2g}' for v in rec.lam]} PSNR {auto:.2f} dB; "
        f"best of sweep lambda {lams[best]:.2g} PSNR {values[best]:.2f} dB"
    )
    assert auto >= values[best] - 1.0, (
        f"{name}: auto lambda {rec.lam} gives {auto:.2f} dB, "
        f"the sweep's best (lambda {lams[best]:.3g}) {values[best]:.2f} dB"
    )


def test_lambda_override_is_honoured(bench: Bench) -> None:
    y = bench.capture("letters")
    shape = bench.setup.scene.shape
    auto = bench.reconstruct("letters")
    fixed = reconstruct_scene(bench.system, y, scene_shape=shape, lam=0.05)
    assert fixed.lam == [0.05, 0.05, 0.05]
    assert fixed.diagnostics["channels"][0]["lambda"] == 0.05
    per_channel = reconstruct_scene(bench.system, y, scene_shape=shape, lam=[1e-4, 0.05, 0.5])
    assert per_channel.lam == [1e-4, 0.05, 0.5]
    # the green channel was solved with the same λ both times, the others not
    np.testing.assert_allclose(
        per_channel.image[:, :, 1], fixed.image[:, :, 1], rtol=1e-4, atol=1e-8
    )
    tv = [
        total_variation(per_channel.image[:, :, c]) / per_channel.image[:, :, c].sum()
        for c in (0, 2)
    ]
    assert tv[0] > tv[1], "a larger λ must give a flatter image"
    assert not np.allclose(fixed.image, auto.image, rtol=1e-2)
    for bad in (-1.0, float("nan"), [0.1, 0.2]):
        with pytest.raises(InputError):
            reconstruct_scene(bench.system, y, scene_shape=shape, lam=bad)


@pytest.mark.parametrize("name", ["letters", "mushroom"])
def test_background_cancellation_survives_strong_tilted_ambient(bench: Bench, name: str) -> None:
    """50 % ambient light with a tilt costs under 2 dB; a plain least-squares fit loses > 5 dB.

    At a fixed photon count at the brightest pixel, 50 % more light leaves the
    scene's own signal 1/1.5 of the electrons: where photon noise limits the
    reconstruction that alone costs up to 10·log10(1.5) ≈ 1.8 dB.
    """
    truth = bench.truth(name)
    clean = psnr(bench.reconstruct(name, ambient=0.0, lam=1e-3).image, truth)
    for tilt in ((0.3, -0.2), (0.6, -0.5)):
        lit = psnr(bench.reconstruct(name, ambient=0.5, tilt=tilt, lam=1e-3).image, truth)
        print(f"{name}: λ 1e-3, no ambient {clean:.2f} dB, 50 % ambient tilt {tilt}: {lit:.2f} dB")
        assert lit >= clean - 2.0
    auto = psnr(bench.reconstruct(name, ambient=0.5).image, truth)
    print(f"{name}: automatic λ, 50 % ambient: {auto:.2f} dB")
    assert auto >= PSNR_FLOOR[name]

    def plain_least_squares(y):
        f = np.linalg.lstsq(bench.a, y.reshape(-1, 3).astype(np.float64), rcond=None)[0]
        return psnr(np.maximum(f, 0.0).reshape(truth.shape), truth)

    dark = plain_least_squares(bench.capture(name, ambient=0.0))
    lit = plain_least_squares(bench.capture(name, ambient=0.5))
    assert lit < dark - 5.0, "the ambient light should be strong enough to matter"


def test_to_display_is_8_bit_with_one_scale_for_all_channels() -> None:
    img = np.zeros((4, 5, 3))
    img[..., 0] = 1.0
    img[..., 1] = 0.25
    img[0, 0] = [-1.0, 0.0, 0.0]
    out = to_display(img, percentile=100)
    assert out.dtype == np.uint8 and out.shape == img.shape
    assert out[1, 1, 0] == 255 and 0 < out[1, 1, 1] < 255 and out[1, 1, 2] == 0
    assert tuple(out[0, 0]) == (0, 0, 0)


# ================================================================== ensemble


def test_shifted_position_moves_the_shadow_by_whole_scene_pixels() -> None:
    """Geometry: p_{h,v} moves the occluder's projection on the scene plane by (h W, v H)."""
    setup = small_setup(wall=(32, 32), scene=(8, 10))
    d = setup.wall.distance
    w, hgt = setup.scene.patch_width, setup.scene.patch_height
    rng = np.random.default_rng(0)
    for h, v in [(1, 0), (0, 1), (-6, 4), (2.5, -3)]:
        p = np.asarray(TRUE_POSITION)
        q = shifted_position(setup, p, h, v)
        assert q[1] == p[1]
        for _ in range(5):
            wall_pt = np.array(
                [rng.uniform(*setup.wall.x_range), d, rng.uniform(*setup.wall.z_range)]
            )

            def on_scene(o, wall_pt=wall_pt):
                t = d / (d - o[1])  # from the wall point through o to y = 0
                return wall_pt + (o - wall_pt) * t

            delta = on_scene(q) - on_scene(p)
            np.testing.assert_allclose(delta[[0, 2]], [h * w, v * hgt], rtol=1e-12, atol=1e-12)


def test_image_shift_inverts_shifted_position() -> None:
    """image_shift(p_{h,v}, p) = (v, h) for fractional shifts; no shift for a depth change."""
    setup = small_setup(wall=(32, 32), scene=(8, 10))
    p = np.asarray(TRUE_POSITION)
    for h, v in [(1, 0), (0, 1), (-6, 4), (2.5, -3), (0.3, 0.7)]:
        assert image_shift(setup, shifted_position(setup, p, h, v), p) == pytest.approx((v, h))
    assert image_shift(setup, p + np.array([0.0, 0.01, 0.0]), p) == (0.0, 0.0)


def test_translate_image_agrees_with_shift_image_for_whole_pixels() -> None:
    """Integer shifts move pixels exactly (inside); half a pixel moves a ramp by half a step."""
    rng = np.random.default_rng(3)
    a = rng.random((9, 11, 3))
    for rows, cols in [(1, 2), (-2, 1), (0, -3)]:
        ref = shift_image(a, rows, cols)
        ok = np.isfinite(ref)
        np.testing.assert_allclose(translate_image(a, rows, cols)[ok], ref[ok], atol=1e-12)
    # cubic splines reproduce a ramp; the edges' continuation fades within a few pixels
    ramp = np.tile(np.arange(11.0), (9, 1))
    moved = translate_image(ramp, 0, 0.5)
    np.testing.assert_allclose(moved[:, 4:-4], ramp[:, 4:-4] - 0.5, atol=2e-3)


def test_shift_image_convention() -> None:
    a = np.arange(12.0).reshape(3, 4)
    out = shift_image(a, 1, 2)  # out[i, j] = a[i − 1, j − 2]
    assert np.isnan(out[0]).all() and np.isnan(out[:, :2]).all()
    np.testing.assert_array_equal(out[1:, 2:], a[:-1, :-2])
    back = shift_image(out, -1, -2)
    np.testing.assert_array_equal(back[:-1, :-2], a[:-1, :-2])
    np.testing.assert_array_equal(shift_image(a, 0, 0), a)
    assert np.isnan(shift_image(a, 3, 0)).all()
    rgb = np.stack([a, 2 * a, 3 * a], axis=-1)
    np.testing.assert_array_equal(shift_image(rgb, -1, 1)[:2, 1:, 2], 3 * a[1:, :-1])


def test_trimmed_mean_semantics() -> None:
    nan = np.nan
    stack = np.array(
        [
            [[0.10, 0.0], [0.5, nan]],
            [[0.20, 0.25], [0.5, nan]],
            [[0.30, 0.5], [0.5, 0.7]],
            [[0.90, 1.0], [0.5, nan]],
            [[nan, 0.25], [0.5, nan]],
        ]
    )
    out = trimmed_mean(stack, 0.25)
    # pixel (0,0): median of the finite samples 0.25 → 0.9 is dropped, NaN ignored
    assert out[0, 0] == pytest.approx(0.2)
    # pixel (0,1): median 0.25; |0 − 0.25| = 0.25 is kept (≤ θ), 1.0 dropped
    assert out[0, 1] == pytest.approx((0.0 + 0.25 + 0.5 + 0.25) / 4)
    assert out[1, 0] == pytest.approx(0.5)
    assert out[1, 1] == pytest.approx(0.7)  # one finite sample
    # θ large: the plain mean of the finite samples; θ = 0: the samples equal to the median
    np.testing.assert_allclose(trimmed_mean(stack, 10.0)[0, 0], np.mean([0.1, 0.2, 0.3, 0.9]))
    assert trimmed_mean(stack, 0.0)[0, 1] == pytest.approx(0.25)


def _correlation_by_lag(image: np.ndarray, truth: np.ndarray, max_lag: int = 3) -> np.ndarray:
    """Normalized correlation of shift_image(image, dv, dh) with the truth, (2L+1, 2L+1)."""
    a, b = image.mean(axis=2), truth.mean(axis=2)
    out = np.full((2 * max_lag + 1, 2 * max_lag + 1), -np.inf)
    for i, dv in enumerate(range(-max_lag, max_lag + 1)):
        for j, dh in enumerate(range(-max_lag, max_lag + 1)):
            s = shift_image(a, dv, dh)
            ok = np.isfinite(s)
            if ok.sum() < 12:
                continue
            x, z = s[ok] - s[ok].mean(), b[ok] - b[ok].mean()
            out[i, j] = float((x * z).sum() / np.sqrt((x * x).sum() * (z * z).sum()))
    return out


@pytest.mark.parametrize("h, v", [(2, 0), (0, 2), (2, 2), (-2, 1), (1, -2)])
def test_registration_undoes_the_shift_of_a_shifted_position(bench: Bench, h: int, v: int) -> None:
    """A at shifted_position(h, v) shifts the image; shift_image(img, v, h) registers it."""
    name = "letters"  # structure along both axes
    truth = bench.truth(name)
    y = bench.capture(name, photons=1e7)
    a = TransportModel(bench.setup).matrix(shifted_position(bench.setup, TRUE_POSITION, h, v))
    rec = reconstruct_scene(a.astype(np.float64), y, scene_shape=bench.setup.scene.shape, lam=1e-3)
    registered = shift_image(rec.image, v, h)
    lag = 3
    before = _correlation_by_lag(rec.image, truth, lag)
    after = _correlation_by_lag(registered, truth, lag)
    peak = np.unravel_index(int(np.argmax(after)), after.shape)
    assert (peak[0] - lag, peak[1] - lag) == (0, 0), after
    # unregistered, the best alignment is the shift itself, and zero lag is poor
    peak = np.unravel_index(int(np.argmax(before)), before.shape)
    assert (peak[0] - lag, peak[1] - lag) == (v, h), before
    assert after[lag, lag] > before[lag, lag] + 0.3
    assert after[lag, lag] > 0.6
    # the shift as image_shift finds it from the two positions, undone by translate_image
    dv, dh = image_shift(
        bench.setup, shifted_position(bench.setup, TRUE_POSITION, h, v), TRUE_POSITION
    )
    assert (dv, dh) == pytest.approx((v, h))
    inside = np.isfinite(registered[:, :, 0])  # not continued from the edge

    def agreement(image: np.ndarray) -> float:
        a, b = image.mean(axis=2)[inside], truth.mean(axis=2)[inside]
        return float(np.corrcoef(a, b)[0, 1])

    moved_back = agreement(translate_image(rec.image, dv, dh))
    assert moved_back > agreement(rec.image) + 0.3
    assert moved_back > agreement(translate_image(rec.image, -dv, -dh)) + 0.3
    assert moved_back > 0.6


def test_channel_at_scale_adds_perturbations_to_the_channel() -> None:
    """h(y + n) = h(y) + h(n) at the channel's scale: what the Stein probes rely on."""
    setup = small_setup()
    system = NormalSystem.build(TransportModel(setup).matrix(TRUE_POSITION), setup.wall.shape)
    rng = np.random.default_rng(3)
    y = rng.uniform(1.0, 2.0, setup.wall.shape)
    n = 0.05 * rng.standard_normal(setup.wall.shape)
    base = system.channel(y)
    again = system.channel_at_scale(y, base.scale)
    np.testing.assert_allclose(again.rhs, base.rhs, rtol=1e-12)
    assert again.dd == pytest.approx(base.dd, rel=1e-12)
    probe = system.channel_at_scale(n, base.scale)
    total = system.channel_at_scale(y + n, base.scale)
    # Âᵀ is applied in single precision (the kernels' output): additive to float32 rounding
    scale = np.abs(total.rhs).max()
    np.testing.assert_allclose(total.rhs, base.rhs + probe.rhs, rtol=0, atol=1e-5 * scale)
    assert probe.scale == base.scale and np.abs(probe.rhs).max() > 0


def test_lambda_budget_counts_from_the_non_negative_floor_when_that_misses_the_target() -> None:
    """A scene the least-squares fit can only match with negative values.

    Non-negativity alone then keeps every residual above R_LS + α·N·σ̂²; the
    rule must not fall back to the smallest λ (the noisiest image) but give
    the same budget from the non-negative fit's own floor.
    """
    from periscope.engine.inverse.reconstruct import LAMBDA_GRID, discrepancy_lambda

    rng = np.random.default_rng(3)
    wall, shape = (8, 10), (3, 4)
    a = rng.uniform(0.5, 1.5, size=(wall[0] * wall[1], shape[0] * shape[1]))
    system = NormalSystem.build(a, wall)
    g = np.where(rng.uniform(size=shape[0] * shape[1]) < 0.5, -1.0, 1.0)
    y = (a @ g).reshape(wall) + 0.01 * rng.standard_normal(wall)
    data = [system.channel(y)]
    _, r_ls = system.least_squares(data[0])
    budget = 0.3 * system.n * r_ls / (system.m - system.n)
    lams, image, infos = discrepancy_lambda(system, data, shape)
    tried = dict(zip(infos[0]["lambda"], infos[0]["residual"], strict=True))
    floor = tried[float(np.min(LAMBDA_GRID))]
    assert floor > r_ls + budget  # the old target is out of reach
    assert infos[0]["target"] == pytest.approx(floor + budget)
    assert lams[0] > np.min(LAMBDA_GRID)
    assert tried[lams[0]] <= infos[0]["target"]
    assert np.all(image >= 0)
