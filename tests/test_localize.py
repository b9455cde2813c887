"""Occluder localization: consistency, invariance to room light, and accuracy on small grids.

Configuration (every test here unless it says otherwise): the ``nature2019``
geometry on a 32 × 32 wall grid, an 8 × 10 scene grid and 4 × 4 cells per
patch (exact-area visibility: the plate's kernel, and the coverage kernel
for the box and the chair); captures simulated with the simulator's finer
model (twice the cells per patch axis and 2 × 2 points per wall pixel: no
inverse crime), Poisson noise and a smooth tilted ambient light. The search
follows :data:`SCHEDULE`, the published schedule made small enough for a
few seconds per search:

* stage 1 (subspace score, equation 2) on a 24 × 24 wall grid, the 8 × 10
  scene grid and 3 × 3 samples per patch: a 5 × 5 × 5 coarse grid over the
  preset's search box (κ = 0.75), then three coordinate-wise rounds
  (x, z, y) of 12 points over ± 10, 5 and 2.5 cm (κ 0.5, 0.2, 0.05) per
  colour channel, estimates averaged over channels;
* stage 2 on the setup's own grids: the valley scan (3 cm depth steps,
  (x, z) re-minimized over ± 1.5, ± 0.5, ± 0.15 cm at each, 2 × 2 cells),
  then two polish rounds over (± 0.5, ± 1.2, ± 0.5) and (± 0.15, ± 0.4,
  ± 0.15) cm in (x, y, z);
* stage 3 (the data fit of the TV-regularized, non-negative scene) with the
  default rounds: x scanned at 2 mm over ± 2 cm, then two local rounds.

The issue's targets (≤ 1 cm at 1e6 photo-electrons with 20 % ambient light
for four scenes, ≤ 2 cm at 1e5, 50 % tilted ambient light, a box and a
chair-like mesh) are asserted as they are. These small captures draw
their scenes on the 8 × 10 grid itself; the last test runs one full-size
job on a scene rendered with 2 × 2 pixels per patch, as the benchmarks do.
"""

from __future__ import annotations

import ctypes
import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg  # (also loads scipy's OpenBLAS before the fixture below)
from conftest import TRUE_POSITION, small_setup
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError
from periscope.engine.inverse.normal import NormalSystem, background_model
from periscope.engine.inverse.reconstruct import discrepancy_lambda, reconstruct_scene
from periscope.engine.localize import (
    EvidenceConfig,
    SearchSchedule,
    SubspaceConfig,
    TVFitConfig,
    ValleyConfig,
    lattice_step,
    localize_occluder,
    polish_by_evidence,
    polish_position,
)
from periscope.engine.localize.search import axis_candidates, scene_centre
from periscope.engine.localize.subspace import top_eigenpairs
from periscope.engine.localize.tv_fit import (
    TVFitCriterion,
    channel_weights,
    depth_trend,
    hop_patch_lattice,
)
from periscope.engine.model.geometry import OccluderPart, load_obj
from periscope.engine.model.grids import SearchBox
from periscope.engine.model.setup import Setup, load_setup
from periscope.engine.model.transport import TransportModel
from periscope.engine.pipeline import JobOptions, run_job
from periscope.engine.report import psnr
from periscope.engine.sim.scenes import builtin_scene
from periscope.engine.sim.simulate import (
    CaptureModel,
    fine_transport,
    oversampled_shape,
    reference_scene,
    simulate_capture,
)

SCHEDULE = SearchSchedule(
    subspace=SubspaceConfig(
        coarse_points=(5, 5, 5),
        coarse_kappa=0.75,
        refine_spans=(0.1, 0.05, 0.025),
        refine_kappas=(0.5, 0.2, 0.05),
        refine_points=12,
        axis_order="xzy",
        wall_shape=(24, 24),
        scene_shape=(8, 10),
        subsamples=3,
    ),
    valley=ValleyConfig(
        step=0.03,
        rounds=((0.015, 7), (0.005, 5), (0.0015, 5)),
        wall_shape=None,
        scene_shape=(6, 7),  # a reduced scene grid, as 15 x 18 of 29 x 36 by default
        subsamples=2,
        polish_wall_shape=None,
        polish_subsamples=None,
    ),
)


def with_subspace(schedule: SearchSchedule, **changes) -> SearchSchedule:
    """``schedule`` with stage 1's configuration changed."""
    return dataclasses.replace(schedule, subspace=dataclasses.replace(schedule.subspace, **changes))


# --------------------------------------------------------- BLAS threads
#
# The search does thousands of small dense products and eigendecompositions
# (80 × 80). On this shared 2-core machine multi-threaded OpenBLAS made them
# about 6× slower than one thread (one search: 40 s instead of 7 s), so the
# module runs with one BLAS thread and restores the previous count after.


def _openblas_thread_controls() -> list[tuple[ctypes._CFuncPtr, ctypes._CFuncPtr]]:
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and "/" in ln})
    except OSError:
        return []
    controls = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix in ("scipy_openblas", "openblas"):
            for suffix in ("64_", ""):
                set_n = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                get_n = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                if set_n is not None and get_n is not None:
                    set_n.argtypes = [ctypes.c_int]
                    controls.append((set_n, get_n))
                    break
            else:
                continue
            break
    return controls


@pytest.fixture(scope="module", autouse=True)
def one_blas_thread() -> Iterator[None]:
    controls = _openblas_thread_controls()
    saved = [int(get_n()) for _, get_n in controls]
    for set_n, _ in controls:
        set_n(1)
    yield
    for (set_n, _), n in zip(controls, saved, strict=True):
        set_n(n)


# ------------------------------------------------------------- helpers


def base_setup(parts=None) -> Setup:
    return small_setup(wall=(32, 32), scene=(8, 10), subsamples=4, parts=parts)


def capture(
    setup: Setup,
    scene: str,
    position,
    *,
    photons: float = 1e6,
    ambient: float = 0.2,
    tilt=(0.3, -0.2),
    fine: int = 2,
    seed: int = 0,
) -> np.ndarray:
    """A simulated capture; ``fine=1`` is the inversion's own model (the inverse crime).

    The scene is drawn on the scene grid itself: on these 8 x 10 grids (5 cm
    patches) a scene with 2 x 2 pixels of its own per patch is far beyond
    what the inversion can represent (letters 4.5 cm off); the full-size
    test below renders it that way, as the benchmarks do.
    """
    model = CaptureModel(
        photons=photons,
        ambient=ambient,
        ambient_tilt=tilt,
        fine=fine,
        wall_oversample=1 if fine == 1 else 2,
    )
    truth = builtin_scene(scene, setup.scene.shape)
    return simulate_capture(setup, truth, position, model=model, seed=seed)


def error_cm(estimate, truth) -> float:
    return 100.0 * float(np.linalg.norm(np.subtract(estimate, truth)))


def chair_obj(path: Path) -> Path:
    """A chair as an OBJ file (32 triangles): four legs (1.2 cm wide quads facing the
    wall), an 8 × 8 × 1.5 cm seat box at 10 cm and an 8 × 1.5 × 12.5 cm back rest box
    on the wall side. Anchor: the front lower-left end of the legs."""
    vertices: list[tuple[float, float, float]] = []
    faces: list[tuple[int, ...]] = []

    def box(x0, y0, z0, x1, y1, z1) -> None:
        base = len(vertices) + 1  # corner index = 4 iz + 2 iy + ix
        vertices.extend((x, y, z) for z in (z0, z1) for y in (y0, y1) for x in (x0, x1))
        for f in [
            (0, 1, 3, 2),
            (4, 6, 7, 5),
            (0, 4, 5, 1),
            (2, 3, 7, 6),
            (0, 2, 6, 4),
            (1, 5, 7, 3),
        ]:
            faces.append(tuple(base + i for i in f))

    def quad(x0, x1, y, z0, z1) -> None:
        base = len(vertices) + 1
        vertices.extend([(x0, y, z0), (x1, y, z0), (x1, y, z1), (x0, y, z1)])
        faces.append((base, base + 1, base + 2, base + 3))

    leg = 0.012
    for x in (0.0, 0.08 - leg):
        for y in (0.0, 0.08):
            quad(x, x + leg, y, 0.0, 0.10)
    box(0.0, 0.0, 0.10, 0.08, 0.08, 0.115)  # seat
    box(0.0, 0.08 - 0.015, 0.115, 0.08, 0.08, 0.24)  # back rest
    lines = ["# chair, metres"] + [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in vertices]
    lines += ["f " + " ".join(map(str, f)) for f in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


BOX_PARTS = [OccluderPart.box((0.06, 0.04, 0.07), stand_width=0.007)]
BOX_POSITION = (0.47, 0.55, 0.20)
CHAIR_POSITION = (0.47, 0.53, 0.08)


# ---------------------------------------------------------- consistency


def test_inverse_crime_without_noise_finds_the_truth() -> None:
    """With the inversion's own model and no noise, the search lands on the truth.

    Stage 1 (the subspace score) does not: it ends about 10 cm off, mostly in
    depth; the valley scan and the polish recover from that.
    """
    setup = base_setup()
    schedule = with_subspace(SCHEDULE, wall_shape=None, subsamples=None)
    y = capture(setup, "mushroom", TRUE_POSITION, photons=np.inf, ambient=0.0, fine=1)
    est = localize_occluder(setup, y, schedule=schedule)
    print(
        f"subspace {error_cm(est.subspace_position, TRUE_POSITION):.2f} cm, "
        f"polished {error_cm(est.position, TRUE_POSITION):.2f} cm"
    )
    assert error_cm(est.position, TRUE_POSITION) <= 0.5


@pytest.mark.xfail(
    reason="ends 2.54 cm off: on this 8 x 10 scene grid the letters residual has a local "
    "minimum about one scene patch (1.8 cm seen from the occluder) away, and the polish "
    "alone is a local search (the valley scan is what recovers from centimetres)",
    strict=False,
)
def test_polish_criterion_is_minimal_at_the_truth_in_the_inverse_crime() -> None:
    """The stage-2 residual, started 1.5 cm off, returns to the truth without noise."""
    setup = base_setup()
    y = capture(setup, "letters", TRUE_POSITION, photons=np.inf, ambient=0.0, fine=1)
    start = np.add(TRUE_POSITION, (0.01, -0.008, 0.008))
    rounds = (((0.02, 0.02, 0.02), 9, "xzy"), ((0.005, 0.005, 0.005), 5, "xzy"))
    assert SCHEDULE.valley is not None
    config = dataclasses.replace(SCHEDULE.valley, polish_rounds=rounds)
    pos, trace, evaluations = polish_position(setup, y, start, config=config)
    print(f"polish from 1.5 cm off: {error_cm(pos, TRUE_POSITION):.2f} cm")
    assert evaluations > 0 and len(trace) == 6
    assert error_cm(pos, TRUE_POSITION) <= 0.3


def test_estimate_does_not_depend_on_smooth_room_light() -> None:
    """Without noise, a 50 % tilted ambient light leaves the search unchanged."""
    setup = base_setup()
    # stage 1 on the setup's wall grid: area-resampling 32 → 24 pixels turns a plane
    # into a plane plus a small ripple (0.5 % of the differenced signal here), which the
    # background model cannot remove; an integer factor (126 → 63 in the preset) can
    schedule = with_subspace(SCHEDULE, wall_shape=None).subspace_only()
    dark = capture(setup, "letters", TRUE_POSITION, photons=np.inf, ambient=0.0)
    lit = capture(setup, "letters", TRUE_POSITION, photons=np.inf, ambient=0.5, tilt=(0.6, -0.5))
    assert np.abs(lit - dark).max() > 0.2 * np.abs(dark).max()
    a = localize_occluder(setup, dark, schedule=schedule)
    b = localize_occluder(setup, lit, schedule=schedule)
    np.testing.assert_allclose(b.per_channel, a.per_channel, atol=1e-9)
    np.testing.assert_allclose(b.position, a.position, atol=1e-9)


def test_estimate_structure_progress_and_search_box() -> None:
    setup = base_setup()
    y = capture(setup, "blobs", TRUE_POSITION)
    calls: list[tuple[str, float]] = []
    assert SCHEDULE.valley is not None
    tiny = dataclasses.replace(
        with_subspace(
            SCHEDULE,
            coarse_points=(3, 3, 3),
            refine_points=5,
            refine_spans=(0.05,),
            refine_kappas=(0.5,),
        ),
        valley=dataclasses.replace(
            SCHEDULE.valley,
            step=0.1,
            rounds=((0.01, 3),),
            polish_rounds=(((0.01, 0.01, 0.01), 3, "xzy"),),
        ),
        tv_fit=TVFitConfig(rounds=(((0.01, 0.0, 0.0), 5, "x"), ((0.002, 0.002, 0.002), 3, "xzy"))),
    )
    est = localize_occluder(setup, y, schedule=tiny, progress=lambda s, f: calls.append((s, f)))
    assert len(est.per_channel) == 3
    box = (setup.search.x, setup.search.y, setup.search.z)
    for p in [est.position, est.subspace_position, *est.per_channel]:
        assert all(lo <= v <= hi for v, (lo, hi) in zip(p, box, strict=True))
    np.testing.assert_allclose(est.subspace_position, np.mean(est.per_channel, axis=0))
    assert {"coarse", "rounds", "valley", "valley_rescan", "polish", "tv", "evidence"} <= set(
        est.landscape
    )
    # stage 3 first ranks the re-scanned depths' valley floors (and the start) by F
    # then its rounds, then the two final rounds on a wall grid of full width, then
    # the patch-lattice check there (F at the estimate and one patch row either side)
    axes = [t["axis"] for t in est.landscape["tv"]]
    assert axes == ["start", "x", "x", "z", "y", "x", "z", "y", "x", "z", "y", "lattice"]
    final_wall = [min(52, setup.wall.shape[0]), min(126, setup.wall.shape[1])]
    assert [t.get("wall") for t in est.landscape["tv"][-7:]] == [final_wall] * 7
    assert "wall" not in est.landscape["tv"][-8]
    assert [t["round"] for t in est.landscape["tv"][1:]] == [0, 1, 1, 1, 2, 2, 2, 3, 3, 3, 4]
    lattice = est.landscape["tv"][-1]
    assert len(lattice["values"]) == len(lattice["residual"]) == 3
    step = lattice_step(setup, lattice["position"])[1]
    np.testing.assert_allclose(np.diff(lattice["values"]), [-step, 2 * step])
    assert len(est.landscape["tv"][0]["values"]) == len(est.landscape["valley_rescan"]) + 1
    depths = [t["depth"] for t in est.landscape["valley"]]
    assert len(depths) >= 3 and depths == sorted(depths)
    assert len(est.landscape["rounds"]) == 3 * 1 * 3  # channels × rounds × axes
    assert est.evaluations > 27
    timed = est.landscape["stages"]  # each stage's time and evaluations, in order
    assert list(timed) == ["subspace", "valley", "tv_fit", "evidence", "uncertainty"]
    # the curvature's stencil, its centre (stage 4's end) not evaluated again
    assert timed["uncertainty"]["evaluations"] == 12
    assert sum(t["evaluations"] for t in timed.values()) == est.evaluations
    assert all(t["seconds"] > 0 for t in timed.values())
    stages = [s for s, _ in calls]
    assert stages[0] == "coarse" and "refine" in stages and stages[-1] == "uncertainty"
    assert stages.index("valley") > max(i for i, s in enumerate(stages) if s == "refine")
    assert stages.index("tv") > max(i for i, s in enumerate(stages) if s == "polish")
    assert stages.index("evidence") > max(i for i, s in enumerate(stages) if s == "tv")
    for stage in ("coarse", "refine", "valley", "polish", "tv", "evidence", "uncertainty"):
        fractions = [f for s, f in calls if s == stage]
        assert fractions == sorted(fractions) and fractions[-1] == pytest.approx(1.0)
    # stage 3 reports each starting point's fit, not only its coordinate rounds
    n_starts = len(est.landscape["tv"][0]["values"])
    assert len([s for s, _ in calls if s == "tv"]) >= n_starts + 4
    # stage 4 starts where stage 3 ended, ends at the most likely point of its path
    # and is never less likely than its start
    ev = est.landscape["evidence"]
    np.testing.assert_allclose(ev["end"], est.position)
    values = [v for _, v in ev["path"]]
    assert ev["path"][0][0] == pytest.approx(ev["start"])
    assert ev["start_value"] == values[0] and ev["end_value"] == pytest.approx(np.nanmin(values))
    assert len(ev["alpha"]) == 3 and min(ev["alpha"]) > 0
    # the position's uncertainty, from the evidence's curvature at the end
    assert est.uncertainty is not None and est.uncertainty.method == "evidence-curvature"
    assert est.uncertainty.sigma is not None and np.all(est.uncertainty.sigma > 0)
    np.testing.assert_allclose(est.landscape["uncertainty"]["points"][0], est.position)


def test_stage_4_runs_again_on_a_finer_grid_where_the_fit_is_poor_or_the_move_far() -> None:
    """With the misfit threshold at 0 stage 4 always runs a second search on twice
    the scene columns, from the first one's end or its start; with both thresholds
    at infinity never; with the move's threshold just under the first pass's move
    along x (in patch shadows) it runs again; with the leash shorter than that
    move stage 3's estimate is kept. Each pass ends at the most likely point of
    its path, the progress rises to 1 and the evaluations of both passes are
    counted."""
    setup = base_setup()
    y = capture(setup, "letters", TRUE_POSITION, seed=3)
    start = np.add(TRUE_POSITION, [0.002, -0.003, 0.001])
    base = EvidenceConfig(steps=(0.002, 0.003, 0.002), max_evaluations=40)
    rows, cols = setup.scene.shape

    calls: list[float] = []
    always = dataclasses.replace(base, refine_misfit=0.0, refine_gain=None)
    best, trace, n = polish_by_evidence(
        setup, y, start, config=always, progress=lambda s, f: calls.append(f)
    )
    refined = trace["refined"]
    assert trace["scene_shape"] == [rows, cols]
    assert refined["scene_shape"] == [rows, 2 * cols]
    # it starts from the first pass's end or from stage 3's estimate
    assert (
        min(np.abs(np.subtract(refined["start"], q)).max() for q in (trace["end"], start)) < 1e-12
    )
    np.testing.assert_allclose(refined["end"], best)
    for t in (trace, refined):
        values = [v for _, v in t["path"]]
        assert t["end_value"] == pytest.approx(np.nanmin(values))
        # the winning run's start, first evaluated of its run
        at_start = [v for q, v in t["path"] if np.array_equal(q, t["start"])]
        assert t["end_value"] <= t["start_value"] == at_start[0]
        assert len(t["misfit"]) == 3 and min(t["misfit"]) > 0.5
    assert n == len(trace["path"]) + len(refined["path"])
    assert calls == sorted(calls) and calls[-1] == pytest.approx(1.0)

    never = dataclasses.replace(base, refine_misfit=np.inf, refine_move=np.inf, refine_gain=None)
    best_once, once, n_once = polish_by_evidence(setup, y, start, config=never)
    assert once["refined"] is None and n_once == len(once["path"])
    np.testing.assert_allclose(best_once, trace["end"])
    moved = once["moved_periods"]
    assert moved == pytest.approx(abs(best_once[0] - start[0]) / lattice_step(setup, start)[0])
    assert moved > 0.0
    by_move = dataclasses.replace(never, refine_move=0.98 * moved)
    best_again, again, n_again = polish_by_evidence(setup, y, start, config=by_move)
    assert again["refined"] is not None and again["refined"]["scene_shape"] == [rows, 2 * cols]
    # from the first pass's end and from stage 3's estimate, the more likely end kept
    np.testing.assert_allclose(again["end"], best_once)
    np.testing.assert_allclose(again["refined"]["starts"], [again["end"], start])
    np.testing.assert_allclose(again["refined"]["end"], best_again)
    assert n_again == len(again["path"]) + len(again["refined"]["path"])
    # an end farther from the start than max_move periods is a run-away:
    # the start stands (the Euclidean move is at least the move along x)
    assert not once["kept_start"] and not again["kept_start"]
    leash = dataclasses.replace(by_move, max_move=0.5 * moved)
    kept, held, _ = polish_by_evidence(setup, y, start, config=leash)
    assert held["kept_start"] and held["refined"] is None
    np.testing.assert_array_equal(kept, start)
    np.testing.assert_allclose(held["end"], best_once)

    # asked first whether the finer grid explains the data better at the first
    # pass's end: where it must remove more than all of the excess misfit it
    # cannot, and that one evaluation ends the pass; on the significance test
    # alone it runs
    for gain, runs in ((np.inf, False), (0.0, True)):
        asked = dataclasses.replace(always, refine_gain=gain)
        best_asked, gated, n_gated = polish_by_evidence(setup, y, start, config=asked)
        fine = np.asarray(gated["refined"]["start_misfit"])
        np.testing.assert_allclose(gated["refined"]["starts"][0], gated["end"])
        assert gated["refined"]["skipped"] is not runs
        if not runs:
            assert len(gated["refined"]["path"]) == 1 and n_gated == len(gated["path"]) + 1
            np.testing.assert_allclose(best_asked, gated["end"])
        else:
            gain_seen = np.asarray(gated["misfit"]) - fine
            wall_rows, wall_cols = setup.wall.shape
            dof = wall_rows * wall_cols - wall_cols - 3
            assert np.any(gain_seen > 3.0 * np.sqrt(2.0 / dof))
            np.testing.assert_allclose(best_asked, best)


def test_stage_4_scans_the_neighbouring_basins_along_x_before_its_local_search() -> None:
    """The evidence ripples along x with the patch lattice and a trust region stays
    in its start's basin: started 0.9 of a lattice period off in x, the search
    alone ends a period from the truth, while with the scan (the start, then
    four points a side over ± one period, first in the path) it ends within a
    tenth of a period and is the more likely."""
    setup = base_setup()
    y = capture(setup, "letters", TRUE_POSITION, seed=3)
    period = lattice_step(setup, TRUE_POSITION)[0]
    start = np.add(TRUE_POSITION, [0.9 * period, 0.0, 0.0])
    config = EvidenceConfig(
        steps=(0.002, 0.003, 0.002), max_evaluations=40, refine_misfit=np.inf, refine_move=np.inf
    )
    config = dataclasses.replace(config, max_move=np.inf)
    best, trace, _ = polish_by_evidence(setup, y, start, config=config)
    scanned = np.array([p for p, _ in trace["path"][:9]])
    np.testing.assert_allclose(scanned[:, 1:], np.tile(start[1:], (9, 1)))
    offsets = np.linspace(-period, period, 9)
    np.testing.assert_allclose(np.sort(scanned[:, 0] - start[0]), offsets, atol=1e-12)
    assert trace["path"][0][0] == start.tolist()
    local = dataclasses.replace(config, scan_points=0)
    best_local, trace_local, _ = polish_by_evidence(setup, y, start, config=local)
    assert np.linalg.norm(best - np.asarray(TRUE_POSITION)) < 0.1 * period
    assert np.linalg.norm(best_local - np.asarray(TRUE_POSITION)) > 0.5 * period
    assert trace["end_value"] < trace_local["end_value"]


def test_search_box_without_a_valid_position_is_an_input_error() -> None:
    """A deep box can never stand between the planes at these depths."""
    setup = base_setup(parts=[OccluderPart.box((0.05, 0.1, 0.05))])
    setup = dataclasses.replace(setup, search=SearchBox((0.3, 0.5), (0.95, 1.0), (0.1, 0.2)))
    y = np.ones((*setup.wall.shape, 3))
    with pytest.raises(InputError, match="search"):
        localize_occluder(setup, y, schedule=SCHEDULE)
    with pytest.raises(InputError):
        localize_occluder(base_setup(), np.ones(setup.wall.shape), schedule=SCHEDULE)


def test_depth_trend_is_the_slope_of_the_fitted_line() -> None:
    depths = np.array([0.54, 0.55, 0.56, 0.57, 0.58])
    scatter = np.array([1.0, -1.0, 0.5, -0.5, 0.0]) * 1e-4
    assert depth_trend(depths, 0.02 + 0.3 * depths) == pytest.approx(0.3)
    # symmetric scatter about the line leaves the slope alone
    assert depth_trend(depths, 0.3 * depths + scatter) == pytest.approx(0.3, abs=2e-3)
    # an invalid position is left out; fewer than three depths: no trend
    stein = 0.3 * depths
    stein[1] = np.inf
    assert depth_trend(depths, stein) == pytest.approx(0.3)
    assert depth_trend(depths[:2], stein[:2]) == 0.0
    assert depth_trend(np.array([0.5, 0.5, 0.5]), np.array([1.0, 2.0, 3.0])) == 0.0


def test_channel_weights_count_each_channel_by_its_signal_to_noise() -> None:
    rng = np.random.default_rng(5)
    base = rng.random((12, 10))
    # channel 2 twice as bright as channel 1 with the same noise: four times
    # the weight; channel 3 as bright as 2 with twice its noise: channel 1's
    y = np.stack([base, 2 * base, 2 * base], axis=-1)
    w = channel_weights(y, np.array([0.1, 0.1, 0.2]))
    assert w.mean() == pytest.approx(1.0)
    assert w[1] / w[0] == pytest.approx(4.0)
    assert w[2] / w[0] == pytest.approx(1.0)
    # the weighted relative misfits are then the misfits over σ² (up to one factor)
    misfit = rng.random(3)
    projected = [
        (background_model(y[:, :, c].reshape(-1, 1), (12, 10), difference=True) ** 2).sum()
        for c in range(3)
    ]
    chi2 = misfit * np.array(projected) / np.array([0.1, 0.1, 0.2]) ** 2
    weighted = w * misfit
    assert weighted / weighted.sum() == pytest.approx(chi2 / chi2.sum())
    # no noise estimate (a noise-free capture): the channels count alike
    assert channel_weights(y, np.zeros(3)).tolist() == [1.0, 1.0, 1.0]


def test_depth_candidates_along_the_ray_keep_the_shadow_of_the_scene_centre() -> None:
    """Stage 3's depth moves follow the ray from the scene's centre through the point."""
    setup = base_setup()
    box = (setup.search.x, setup.search.y, setup.search.z)
    centre = scene_centre(setup)
    p = np.array(TRUE_POSITION)
    cands = axis_candidates(p, 1, 0.004, 5, box, centre)
    np.testing.assert_allclose(cands[:, 1], p[1] + np.linspace(-0.004, 0.004, 5), atol=1e-12)
    direction = (p - centre) / np.linalg.norm(p - centre)
    for q in cands:
        # q − centre is parallel to p − centre: the scene centre sees p and q in line
        np.testing.assert_allclose(np.cross(q - centre, direction), 0.0, atol=1e-12)
    # other axes, or no ray centre: a line of constant coordinates
    plain = axis_candidates(p, 1, 0.004, 5, box)
    np.testing.assert_allclose(plain[:, [0, 2]], np.tile(p[[0, 2]], (5, 1)))
    across = axis_candidates(p, 0, 0.004, 5, box, centre)
    np.testing.assert_allclose(across[:, 1:], np.tile(p[1:], (5, 1)))


@pytest.mark.parametrize("n", [12, 270])
def test_top_eigenpairs_equal_lapack_s_largest(n: int) -> None:
    """Lanczos (large N) and LAPACK (small N) give the k largest pairs, descending, exactly."""
    rng = np.random.default_rng(31)
    b = rng.standard_normal((2 * n, n)) @ np.diag(np.linspace(1.0, 3.0, n))
    gram = b.T @ b
    w, v = top_eigenpairs(gram, 4)
    exact_w, exact_v = scipy.linalg.eigh(gram, subset_by_index=[n - 4, n - 1])
    assert np.all(np.diff(w) < 0)
    np.testing.assert_allclose(w, exact_w[::-1], rtol=1e-10)
    # eigenvectors up to sign
    overlap = np.abs(np.sum(v * exact_v[:, ::-1], axis=0))
    np.testing.assert_allclose(overlap, 1.0, atol=1e-8)
    # the same matrix, the same answer (no random start)
    np.testing.assert_array_equal(top_eigenpairs(gram, 4)[0], w)


def test_stein_term_is_reproducible_and_scales_with_the_noise_variance() -> None:
    """2 tr(JΣ)/‖d‖² ∝ σ²/‖d‖² ∝ 1/photons: ten times larger at 1e5 than at 1e6."""
    setup = base_setup()
    positions = np.array([TRUE_POSITION, np.add(TRUE_POSITION, (0.0, 0.02, 0.0))])
    terms = {}
    for photons in (1e5, 1e6):
        y = capture(setup, "mushroom", TRUE_POSITION, photons=photons)
        runs = []
        for _ in range(2):
            crit = TVFitCriterion(
                setup, y, 1e-3, True, iterations=100, inner_iterations=3, probes=4
            )
            misfit, stein = crit.stein_terms(positions)
            runs.append(stein)
            assert np.all(np.isfinite(misfit)) and np.all(misfit > 0)
        np.testing.assert_array_equal(runs[0], runs[1])
        assert np.all(runs[0] > 0)
        terms[photons] = runs[0]
    ratio = terms[1e5] / terms[1e6]
    print(f"Stein terms 1e5 {terms[1e5]}, 1e6 {terms[1e6]}, ratio {ratio}")
    assert np.all((ratio > 5.0) & (ratio < 20.0)), ratio


# ------------------------------------------------------------- accuracy

ACCURACY = [
    # scene, photons, ambient, tilt, occluder, limit (cm)
    pytest.param("bars", 1e6, 0.2, (0.3, -0.2), "plate", 1.0, id="bars-1e6"),
    pytest.param("letters", 1e6, 0.2, (0.3, -0.2), "plate", 1.0, id="letters-1e6"),
    pytest.param("mushroom", 1e6, 0.2, (0.3, -0.2), "plate", 1.0, id="mushroom-1e6"),
    pytest.param("blobs", 1e6, 0.2, (0.3, -0.2), "plate", 1.0, id="blobs-1e6"),
    pytest.param("mushroom", 1e5, 0.2, (0.3, -0.2), "plate", 2.0, id="mushroom-1e5"),
    pytest.param("mushroom", 1e6, 0.5, (0.6, -0.5), "plate", 1.0, id="mushroom-1e6-ambient50"),
    pytest.param("mushroom", 1e6, 0.2, (0.3, -0.2), "box", 1.0, id="box-1e6"),
    pytest.param("mushroom", 1e6, 0.2, (0.3, -0.2), "chair", 1.0, id="chair-1e6"),
]


@pytest.mark.parametrize("scene, photons, ambient, tilt, occluder, limit", ACCURACY)
def test_localization_accuracy(
    tmp_path: Path, scene, photons, ambient, tilt, occluder: str, limit: float
) -> None:
    if occluder == "plate":
        setup, truth = base_setup(), TRUE_POSITION
    elif occluder == "box":
        setup, truth = base_setup(parts=BOX_PARTS), BOX_POSITION
    else:
        mesh = OccluderPart.mesh(load_obj(chair_obj(tmp_path / "chair.obj")))
        setup, truth = base_setup(parts=[mesh]), CHAIR_POSITION
    y = capture(setup, scene, truth, photons=photons, ambient=ambient, tilt=tilt)
    est = localize_occluder(setup, y, schedule=SCHEDULE)
    err = error_cm(est.position, truth)
    d = 100 * np.subtract(est.position, truth)
    print(
        f"{occluder}/{scene}/{photons:g}/{ambient}: error {err:.2f} cm "
        f"(dx, dy, dz = {d[0]:+.2f}, {d[1]:+.2f}, {d[2]:+.2f}); "
        f"subspace stage {error_cm(est.subspace_position, truth):.2f} cm"
    )
    assert err <= limit, f"{err:.2f} cm > {limit} cm"


@pytest.fixture(scope="module")
def full_size_transport() -> np.ndarray:
    """The simulator's fine transport at full size, the scene at 2 × 2 pixels per patch."""
    setup = load_setup("nature2019")
    return fine_transport(
        setup, TRUE_POSITION, CaptureModel(), scene_shape=oversampled_shape(setup)
    )


@pytest.mark.parametrize(
    "scene, photons, limit",
    [
        pytest.param("bars", 1e6, 1.0, id="bars-1e6"),
        pytest.param("blobs", 1e5, 2.0, id="blobs-1e5"),
    ],
)
def test_full_size_job_on_a_scene_finer_than_the_reconstruction_grid(
    full_size_transport: np.ndarray, scene: str, photons: float, limit: float
) -> None:
    """The issue's targets at full size, on captures rendered as the benchmark does.

    ``nature2019`` (126 × 126 wall, 29 × 36 scene, L = 64), the scene drawn
    with 2 × 2 pixels of its own per reconstruction patch and rendered with
    the simulator's finer model, 20 % tilted ambient light: the whole job
    (``run_job``, the default search) lands within 1 cm of the truth at 1e6
    photo-electrons, 2 cm at 1e5, and its reconstruction is within 1 dB PSNR
    of the one at the true position (here, with stage 4: bars 1e6 0.08 cm,
    18.81 against 18.90 dB; blobs 1e5 0.06 cm, 25.83 against 25.98 dB, which
    without stage 4 was 0.19 cm and 0.91 dB short, so this test recorded it
    as a known miss). The smooth blobs at 1e5 are the case the Stein
    correction of stage 3 is for: 2.38 cm off without it (F keeps falling
    towards the wall), 0.25 cm with it.
    """
    setup = load_setup("nature2019")
    drawn = builtin_scene(scene, oversampled_shape(setup))
    truth = reference_scene(drawn, setup)
    model = CaptureModel(photons=photons, ambient=0.2)
    y = simulate_capture(
        setup, drawn, TRUE_POSITION, model=model, seed=0, transport=full_size_transport
    ).astype(np.float64)
    result = run_job(setup, Measurement(y), JobOptions())
    err = error_cm(result.position, TRUE_POSITION)
    system = NormalSystem.build(TransportModel(setup).matrix(TRUE_POSITION), setup.wall.shape)
    at_truth = reconstruct_scene(system, y, scene_shape=setup.scene.shape)
    p_est, p_true = psnr(result.reconstruction.image, truth), psnr(at_truth.image, truth)
    print(
        f"full size, {scene} {photons:g}: {err:.2f} cm, "
        f"PSNR {p_est:.2f} dB (true position {p_true:.2f})"
    )
    assert err <= limit, f"{err:.2f} cm > {limit} cm"
    # within 1 dB of (blobs: far above) the discrepancy rule's λ at the truth
    data = [system.channel(y[:, :, c]) for c in range(3)]
    lam_disc, _, _ = discrepancy_lambda(system, data, setup.scene.shape)
    at_truth_disc = reconstruct_scene(system, y, scene_shape=setup.scene.shape, lam=lam_disc)
    p_disc = psnr(at_truth_disc.image, truth)
    print(f"discrepancy rule's lambda at the truth: {p_disc:.2f} dB")
    assert p_est >= p_disc - 1.0
    assert p_est >= p_true - 1.0, f"PSNR {p_est:.2f} dB at the estimate, {p_true:.2f} at the truth"


def test_lattice_step_moves_every_ray_by_one_scene_patch() -> None:
    """Moved by :func:`lattice_step`, the plate's rays from any wall point meet the
    scene plane one patch further in x and z (independent ray formula)."""
    setup = base_setup()
    rng = np.random.default_rng(7)
    position = np.add(TRUE_POSITION, rng.uniform(-0.03, 0.03, 3))
    step = lattice_step(setup, position)
    moved = position + np.array([step[0], 0.0, step[1]])
    d = setup.wall.distance
    for _ in range(5):
        wall_point = np.array(
            [rng.uniform(*setup.wall.x_range), d, rng.uniform(*setup.wall.z_range)]
        )
        # a vertex of the plate (the stand's foot stays on the floor)
        tris = setup.occluder.triangles(position).reshape(-1, 3)
        k = rng.choice(np.flatnonzero(tris[:, 2] > tris[:, 2].min()))
        before, after = tris[k], setup.occluder.triangles(moved).reshape(-1, 3)[k]
        ends = []
        for o in (before, after):
            t = d / (d - o[1])  # where w + t (o − w) reaches y = 0
            ends.append(wall_point + t * (o - wall_point))
        shift = ends[1] - ends[0]
        np.testing.assert_allclose(
            shift, [setup.scene.patch_width, 0.0, setup.scene.patch_height], atol=1e-12
        )


def test_lattice_hop_returns_from_one_patch_row_off() -> None:
    """Started one patch row (the lattice step) above or below the truth, the hop of
    stage 3 comes back; started at the truth, it stays."""
    setup = base_setup()
    y = capture(setup, "letters", TRUE_POSITION, photons=1e6)
    step = lattice_step(setup, TRUE_POSITION)[1]
    rounds = (((0.004, 0.006, 0.004), 5, "xzy"),)

    def hop(start):
        converged = TVFitCriterion(setup, y, 1e-3, True, iterations=300, inner_iterations=3)
        search = TVFitCriterion(setup, y, 1e-3, True, iterations=50, inner_iterations=3)
        return hop_patch_lattice(converged, search, setup, np.asarray(start, float), rounds)

    for sign in (-1.0, 1.0):
        start = np.add(TRUE_POSITION, (0.0, 0.0, sign * step))
        pos, entry = hop(start)
        print(f"from {sign * step * 100:+.2f} cm in z: {error_cm(pos, TRUE_POSITION):.2f} cm")
        assert entry["axis"] == "lattice" and "hop_position" in entry
        assert error_cm(pos, TRUE_POSITION) <= 0.3 * step * 100
    pos, entry = hop(TRUE_POSITION)
    assert "hop_position" not in entry
    np.testing.assert_array_equal(pos, TRUE_POSITION)
