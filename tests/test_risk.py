"""The weighted Stein risk behind the automatic λ: unbiased, and its descent stops at a minimum."""

from __future__ import annotations

import numpy as np
import pytest
from periscope.engine.inverse.normal import NormalSystem
from periscope.engine.inverse.risk import (
    channel_picks,
    descend_risk,
    descent_step,
    noise_probes,
    weighted_risk,
)
from periscope.engine.inverse.tv import solve_tv_normal

WALL, SHAPE = (12, 14), (4, 5)


def _problem(seed: int = 0) -> tuple[NormalSystem, np.ndarray, np.ndarray]:
    """A positive, smooth-ish transport, its normal system and a piecewise-constant scene."""
    rng = np.random.default_rng(seed)
    rows, cols = WALL
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    centres = rng.uniform([0, 0], [rows, cols], size=(SHAPE[0] * SHAPE[1], 2))
    a = np.stack(
        [np.exp(-((r - y0) ** 2 + (c - x0) ** 2) / 18.0).ravel() for y0, x0 in centres], axis=1
    )
    a += 0.05 * rng.uniform(size=a.shape)
    f = np.ones(SHAPE)
    f[1:3, 2:] = 3.0
    return NormalSystem.build(a, WALL), a, f.ravel()


def _solve(system: NormalSystem, rhs: np.ndarray, lam: float) -> np.ndarray:
    uniform = float(rhs[:, 0].sum() / system.gram.sum())
    res = solve_tv_normal(
        system.gram32,
        rhs,
        np.full(rhs.shape[1], lam),
        SHAPE,
        lipschitz=2.0,
        x0=np.full(rhs.shape, uniform),
        max_iter=300,
        tol=1e-4,
        inner_iter=5,
    )
    return res.images.reshape(system.n, rhs.shape[1])


@pytest.mark.parametrize("lam", [1e-4, 1e-2, 1e-1])
def test_weighted_risk_is_unbiased_for_the_error_of_the_image(lam: float) -> None:
    """Mean of R̂ + ‖g‖²_W over noise draws = mean of ‖ĝ − g‖²_W, W = G(G + μI)⁻¹.

    R̂ is computed from each draw's data alone (two probes of the known
    pixel noise); ‖ĝ − g‖²_W needs the truth. Scale s = 1 keeps g = f.
    """
    system, a, f = _problem()
    sigma, draws, mu = 0.05, 300, 1e-3
    rng = np.random.default_rng(1)
    v, w = system.eigvecs, system.eigvals
    weight = w / (w + mu)
    gc = v.T @ f
    norm_g = float(gc @ (weight * gc))
    estimates, truths = [], []
    for _ in range(draws):
        y = (a @ f).reshape(WALL) + sigma * rng.standard_normal(WALL)
        data = system.channel_at_scale(y, 1.0)
        probes = noise_probes(
            system, y[:, :, None], [data], count=2, seed=int(rng.integers(1 << 30)), sigma=[sigma]
        )
        rhs = np.stack([data.rhs] + [data.rhs + u[:, 0] for u in probes], axis=1)
        sol = _solve(system, rhs, lam)
        g = sol[:, 0]
        risk = weighted_risk(system, data.rhs, g, list(sol[:, 1:].T), [u[:, 0] for u in probes], mu)
        estimates.append(risk + norm_g)
        e = v.T @ (g - f)
        truths.append(float(e @ (weight * e)))
    est, true = np.mean(estimates), np.mean(truths)
    se = np.std(np.asarray(estimates) - np.asarray(truths)) / np.sqrt(draws)
    print(f"lambda {lam}: mean estimate {est:.4f}, mean true {true:.4f}, se {se:.4f}")
    assert abs(est - true) <= 4 * se + 0.1 * true, (est, true, se)


def test_risk_descent_stops_at_a_local_minimum_and_follows_the_truth() -> None:
    """From either end of the grid the descent reaches the same minimum, near the true one."""
    system, a, f = _problem(seed=2)
    sigma = 0.05
    rng = np.random.default_rng(5)
    y = (a @ f).reshape(WALL) + sigma * rng.standard_normal(WALL)
    data = [system.channel_at_scale(y, 1.0)]
    probes = noise_probes(system, y[:, :, None], data, count=4, sigma=[sigma])
    grid = np.logspace(-5, 0, 11)
    mu = [system.least_squares(data[0])[1] / (system.m - system.n)]
    ends = []
    for start in (0, grid.size - 1):
        picks, images, risks = descend_risk(system, data, SHAPE, start, grid, probes, mu)
        i = picks[0]
        for j in (i - 1, i + 1):
            if j in risks[0]:
                assert risks[0][j] >= risks[0][i]
        assert images[0].shape == (system.n,)
        ends.append(i)
    # the image error along the grid, from the truth
    errors = []
    for lam in grid:
        g = _solve(system, data[0].rhs[:, None], float(lam))[:, 0]
        errors.append(float(np.sum((g - f) ** 2)))
    best = int(np.argmin(errors))
    print(f"descent picks {ends}, true best {best}, errors {np.round(errors, 3)}")
    for i in ends:
        assert errors[i] <= 2.0 * errors[best] + 1e-3, (ends, best, errors)


def _walk(curve: list[float], start: int) -> tuple[int, list[int]]:
    """Run :func:`descent_step` on a known R̂ curve; the end and the indices it evaluated."""
    risks: dict[int, float] = {}
    current, todo = descent_step(risks, start, len(curve))
    while todo:
        risks.update({j: curve[j] for j in todo})
        current, todo = descent_step(risks, current, len(curve))
    return current, sorted(risks)


def test_risk_descent_steps_over_a_bump_above_the_start_but_not_below() -> None:
    """Upwards the walk looks two steps ahead; downwards it moves only while R̂ falls."""
    # measured shape (blobs 1e5, green, 1.8 mm off): start on a bump, the
    # step below lower than the start, the minimum four steps above
    bump = [24.0, 22.0, 21.0, 22.0, 24.0, 33.0, 32.0, 15.0, 5.0, 1.0, 0.0, 2.0, 5.0]
    end, seen = _walk(bump, start=5)
    assert end == 10, (end, seen)
    # a flat plateau below the start, a shallow minimum just above it
    # (mushroom 1e5, blue): the walk must not slide down the plateau
    plateau = [0.0, 0.5, 0.0, 1.0, 5.5, 5.0, 3.0, 4.0, 8.0, 20.0]
    end, seen = _walk(plateau, start=5)
    assert end == 6, (end, seen)
    assert min(seen) >= 4
    # a plain descent downwards still reaches the minimum below the start
    down = [9.0, 4.0, 1.0, 0.0, 2.0, 3.0, 5.0, 8.0, 12.0]
    assert _walk(down, start=6)[0] == 3


def test_shared_descent_ends_at_the_colour_risk_minimum_and_channels_stay_in_its_band() -> None:
    """Three channels of one scene at different brightness and noise.

    The descent's end j has the lowest summed R̂ of its window (one step
    down, two up); each channel's pick is its own lowest R̂ within one step
    of j; every channel was evaluated at every λ the descent visited.
    """
    system, a, f = _problem(seed=3)
    rng = np.random.default_rng(7)
    gains, sigmas = (1.0, 0.6, 0.3), (0.03, 0.05, 0.08)
    y = np.stack(
        [
            g * (a @ f).reshape(WALL) + s * rng.standard_normal(WALL)
            for g, s in zip(gains, sigmas, strict=True)
        ],
        axis=-1,
    )
    data = [system.channel_at_scale(y[:, :, c], gains[c]) for c in range(3)]
    probes = noise_probes(system, y, data, count=4, sigma=list(sigmas))
    grid = np.logspace(-5, 0, 11)
    mu = [system.least_squares(d)[1] / (system.m - system.n) for d in data]
    picks, images, risks = descend_risk(system, data, SHAPE, 3, grid, probes, mu)
    total = {i: sum(r[i] for r in risks) for i in risks[0]}
    assert all(set(r) == set(total) for r in risks)
    # the shared end: the summed risk is lowest over its window
    ends = [
        j for j in total if all(total[j] <= total[i] for i in range(j - 1, j + 3) if i in total)
    ]
    assert any(all(abs(p - j) <= 1 for p in picks) for j in ends), (picks, total)
    j = next(j for j in ends if all(abs(p - j) <= 1 for p in picks))
    assert picks == channel_picks(risks, j, band=1)
    for c, p in enumerate(picks):
        assert all(risks[c][p] <= risks[c][i] for i in (j - 1, j, j + 1) if i in risks[c])
        assert images[c].shape == (system.n,)
    print(f"shared end {j}, picks {picks}")


def test_channel_picks_take_each_channel_lowest_risk_within_the_band() -> None:
    """Known curves: a channel whose own minimum is far off moves one step only."""
    red = {3: 5.0, 4: 4.0, 5: 3.0, 6: 2.0, 7: 1.0}  # falls towards 7
    green = {3: 2.0, 4: 1.0, 5: 3.0, 6: 4.0, 7: 5.0}  # minimum at 4
    blue = {4: 2.0, 5: 1.0, 6: 2.0}  # minimum at the shared index
    assert channel_picks([red, green, blue], 5, band=1) == [6, 4, 5]
    assert channel_picks([red, green, blue], 5, band=0) == [5, 5, 5]
    assert channel_picks([red], 5, band=2) == [7]
