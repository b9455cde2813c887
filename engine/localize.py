"""Occluder localization: the subspace search of equation 2, then a model-fit polish.

Stage 1 — subspace score (the paper's equation 2, the supplement's
Algorithm 1). For a candidate anchor p, with B(p) = P D_v A(p) and d = P D_v y (the vertical
difference removes room light constant along columns, equation 7; P removes
the plane it leaves of a light sloping in z),

.. math::

    S(p) = \\lVert U_K(p)^T d \\rVert^2 / \\lVert d \\rVert^2,

U_K the left singular vectors of B(p) whose singular values exceed κ·σ₁
(K ≤ ``max_rank``). The top singular triplets come from the eigenvectors of
BᵀB (N × N, only the top K + 1 computed), never a full SVD:
U_Kᵀd = Σ_K^{-1} V_Kᵀ Bᵀd. The search follows the published schedule: a
coarse joint grid over the setup's ``[search]`` box with κ = 0.75, then
rounds of coordinate-wise refinement (x, then z, then y) over shrinking
spans with κ falling; each colour channel is searched separately and the
estimates are combined (mean by default). These stages run on a reduced
wall grid, scene grid and sampling (``SearchSchedule``).

Stage 2 — follow the residual's valley (optional, on by default). On real
photos the subspace peak is biased by centimetres (``shared/real-photos.md``):
K ≤ 10 singular vectors see only the coarsest shadow structure. Around the
stage-1 estimate we minimize the residual of the full model fitted to all
three channels,

.. math::

    R(p) = \\sum_c \\min_g \\lVert B(p) g - d_c \\rVert^2 + \\mu \\lVert \\nabla g \\rVert^2
           \\,/\\, \\lVert d_c \\rVert^2,

(regularized least squares on the differenced data, normalized so that
σ₁(B) = 1 and μ is dimensionless), with the exact-area visibility kernel for
a flat plate (there R is continuous in p).

R is globally right (lowest at the truth) but, starting centimetres away, a
local search stalls: R is sharply determined across the ray from the
middle of the scene through the occluder and weak, with local minima, along
it — the depth ambiguity (moving along that ray keeps the shadow in place
and only rescales it). Measured on the full-size bars capture: a plain
coordinate search from the subspace estimate stopped 24 cm off, in a local
minimum with R = 0.072 against 0.042 at the truth. So :func:`scan_valley`
steps the depth across the search box, carries the point along the ray,
re-minimizes (x, z) at each depth and keeps the lowest R — first on a
reduced scene grid (15 × 18: ~10× cheaper, and its minimum stays at the
true depth), then again on a finer scene grid (22 × 27, capped at the
setup's) at 1 cm steps over ± 3 cm around that depth (the re-scan).

Stage 3 — :func:`polish_by_tv_fit`: the data fit F of the TV-regularized,
non-negative reconstruction, the channels' misfits in units of their noise
variance (:func:`channel_weights`), first at the valley floor of each re-scanned
depth (F ranks depths that R barely separates), then by coordinate rounds
from the lowest. F alone is biased towards the wall at low photon counts
(there the fit has more degrees of freedom with which to fit the noise), so
it is corrected along depth by Stein's unbiased risk estimate, its
divergence term estimated by Monte Carlo at the valley's floor. Its depth
moves follow the ray from the scene's centre, and a last round runs on a
wall grid of the full width (52 × 126 for ``nature2019``),
where x — which a 52 × 52 grid barely determines — is pinned.

Stage 4 — :func:`polish_by_evidence`: Nelder–Mead from stage 3's estimate
on the evidence −2 log p(y | p), the scene integrated out under a Gaussian
smoothness prior (:mod:`periscope.engine.evidence`), on stage 3's
full-width wall and the setup's scene grid. F's plug-in image and
Monte-Carlo Stein term are biased by as much as the differences between
its basins a millimetre apart; the evidence's complexity term is exact.
Where the fit at its end leaves a misfit χ²/ν above 1.5 (the patches cannot
hold the scene, and the evidence ripples along x with their lattice, by
thousands in −2 log p on a detailed photograph), a second pass runs on
twice the scene columns from that end and from stage 3's estimate and
keeps the more likely end; so it does where the first pass moved more than
half a lattice period along x (past a crest of that ripple). An end more
than two periods from stage 3's estimate (unmodelled detail, such as a
wall albedo) is rejected and stage 3's estimate kept.
:func:`follow_occluder` (the grid carried along with the occluder, which
smooths the ripple but moves the field's edges) is an option, off.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.sparse.linalg
from numpy.typing import NDArray
from periscope.engine.errors import InputError
from periscope.engine.evidence import SceneEvidence
from periscope.engine.noise import estimate_noise_sigma
from periscope.engine.operators import gradient
from periscope.engine.reconstruct import (
    NormalSystem,
    back_project,
    background_gram,
    background_model,
    largest_eigenvalue,
)
from periscope.engine.setup import Setup
from periscope.engine.transport import TransportModel
from periscope.engine.tv import solve_tv_normal
from threadpoolctl import threadpool_limits

ProgressFn = Callable[[str, float], None]
AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class SearchSchedule:
    """Knobs of the search (defaults: the published schedule, made cheaper).

    Attributes
    ----------
    coarse_points : (nx, ny, nz)
        Joint grid over the search box (published: 5 × 5 × 5).
    coarse_kappa : float
        κ of the coarse grid (published 0.75).
    refine_spans, refine_kappas : sequences of float
        Half-widths (m) and κ of each coordinate-wise round (published
        ±0.1, ±0.05, ±0.025 m with κ falling from 0.5 to 0.05).
    refine_points : int
        Points per axis and round (published 30; 11 here: stage 1 only has
        to land in the valley, which stage 2 follows).
    axis_order : str
        Order of the coordinate-wise updates (published "xzy").
    max_rank : int
        Cap on K (published 10).
    wall_shape, scene_shape, subsamples :
        Grids used by stage 1 (reduced for speed, never finer than the setup's;
        ``None`` keeps the setup's).
    combine : {"mean", "median"}
        How per-channel estimates are combined (published: mean).
    polish : bool
        Run stage 2 (the valley scan, when ``valley``, then the polish).
    valley : bool
        Scan the residual's valley along depth before polishing.
    valley_step : float
        Depth step of the scan (m).
    valley_rounds : sequence of (span, points)
        The (x, z) refinement at each depth: half-width (m) and points per
        axis of each round (x, then z; parabolic steps). Two rounds, to
        about 5 mm: the scan only ranks the depths and the re-scan refines
        (x, z) to 0.8 mm at each of its depths; a third round (± 1.5 mm)
        cost a third of the scan.
    valley_wall_shape, valley_scene_shape, valley_subsamples :
        Grids of the scan (``None``: the setup's). A reduced scene grid makes
        the scan ~10× cheaper and still ranks the depths (its minimum stays
        at the true depth), but its (x, z) and its choice among nearby
        depths are coarser; hence the re-scan.
    valley_mesh_subsamples :
        The scan's and the re-scan's samples per patch axis instead of
        ``valley_subsamples`` where the occluder goes through the
        ray-casting kernel (anything but the flat plate). At 2 × 2 point
        samples per patch R is so jagged in (x, z) that the last bits choose
        its line minima: the chair (examples/chair, full size) landed 0.14,
        0.32, 0.26, 0.81 and 0.27 cm off with Gram matrices differing by
        10⁻⁷ of their largest entry (two formulas, three random
        perturbations), its re-scan floors at the true depth up to 1 cm
        apart in x with R from 0.025 to 0.036. At 4 × 4, three of those runs
        (both formulas, the 0.81-cm perturbation) gave 0.23, 0.27 and
        0.25 cm, the floors at the true depth within 0.3 cm of each other
        in x with R 0.0100–0.0101, for 10–15 s more per localization. A box
        at full size landed about as before (mushroom 0.33 → 0.48 cm,
        letters 0.38 → 0.34 cm); on the test suite's 8 × 10 scene grid the
        box goes from 1.87 to 10.0 cm off, a wrong depth (xfail there).
    valley_fine_step, valley_fine_span, valley_fine_rounds :
        The re-scan around the scan's lowest point: depth step and
        half-width (m; span 0 skips it) and the (x, z) rounds.
        The third round (to 0.8 mm, 70 evaluations per job) moves no
        full-size plate estimate by more than 0.01 cm, but without it the
        chair (examples/chair) lands 0.64 cm off instead of 0.34 cm and its
        reconstruction loses 9.7 dB.
    valley_fine_scene_shape :
        The re-scan's scene grid (``None``: the setup's). 22 × 27 against
        the full 29 × 36 (nature2019, eight full-size captures): mean error
        0.41 against 0.44 cm, no capture more than 0.1 cm worse except
        mushroom at 1e6 (0.27 → 0.37 cm), the chair 0.18 → 0.17 cm; with
        594 unknowns instead of 1,044 a re-scan residual's Gram matrix
        costs a third and its Cholesky factor a fifth, the localization
        15–20 % less. 19 × 24 was cheaper again and as good on the plates
        (mean 0.40 cm) but left the chair 0.64 cm off. Skipping the re-scan
        (the valley's 3-cm floors as stage 3's alternatives) was faster
        still but left blobs at 1e6 1.05 cm and mushroom 0.79 cm off.
    polish_rounds : sequence of ((span_x, span_y, span_z), points, order)
        Coordinate rounds of R after the valley: half-widths (m), points per
        axis (odd), axis order. None by default: R ripples with a period of
        about 5 mm in z and a 2.5 mm step could jump a ripple (mushroom, full
        size: 0.08 → 0.72 cm); stage 3 refines instead.
    polish_wall_shape, polish_subsamples :
        Grids of the polish (the scene grid is the setup's).
    polish_mu : float
        μ of the stage-2 smoothness penalty (dimensionless).
    tv_polish : bool
        Run stage 3 (:func:`polish_by_tv_fit`) after stage 2.
    tv_rounds, tv_wall_shape, tv_subsamples, tv_lambda :
        Its coordinate rounds (as ``polish_rounds``), grids and λ. The first
        round scans x alone at 2 mm over ± 2 cm: x is the weakest axis there
        and F ripples with a period of one scene patch seen from the
        occluder (about 5 mm), so a local step can stop a ripple away; the
        parabolic step and the local rounds after it refine within the
        ripple. At 1 mm (41 points) the eight full-size captures landed
        within 0.05 cm of the 2-mm estimates (bars 1e5 0.54 against 0.49 cm,
        the chair 0.22 against 0.17 cm) for 20 more fits per job. The
        ripple belongs to the inversion's piecewise-constant patches sliding
        across the scene's edges as p moves, not to how a test scene is
        drawn: bars rendered with 2 × 2 pixels per patch ripple as on the
        grid, and shifted by a fraction of a patch they move F's x minimum
        by 1–3 mm. ``tv_rounds`` (the flat plate) end with the 2-mm local
        round; a further round at 0.8 mm moved no full-size plate estimate
        by more than 0.05 cm. On a 52 × 52 wall rather than 63 × 63 each fit
        costs two thirds (BᵀB dominates it): with the two changes above
        (11 stage-1 points, two valley rounds) the eight full-size captures
        landed 0.04–0.40 cm off, mean 0.25 cm against 0.33 cm before, for
        a median job of 14.0 against 19.3 s; on 42 × 42 the mean was 0.45 cm,
        blobs at 1e5 1.01 cm off.
    tv_mesh_rounds :
        ``tv_rounds`` where the occluder goes through the ray-casting kernel;
        these keep the 0.8-mm round: without it the chair (examples/chair,
        full size) landed 0.40 instead of 0.24 cm off, 16.45 instead of
        18.87 dB.
    tv_mesh_wall_shape, tv_mesh_subsamples :
        Stage 3's grids instead of ``tv_wall_shape`` and ``tv_subsamples``
        where the occluder goes through the ray-casting kernel (anything but
        the flat plate): there A(p) samples visibility at points, and at 4 × 4
        points per patch F is biased (the chair, full size: F lower 1 cm off
        than at the truth, the estimate 1.12 cm off); 8 × 8 points on a
        42 × 42 wall cost about the same per evaluation and land 0.18 cm off.
    tv_iterations, tv_inner_iterations : int
        FISTA iterations per evaluation of F (warm-started from the previous
        position's images) and FGP iterations per proximal step. 50
        iterations against the previous 100 (the fit is converged at
        neither), on the eight full-size captures: mean error 0.41 → 0.33
        cm, none more than 0.02 cm worse (blobs 1e5 0.68 → 0.16 cm), the
        chair 0.17 → 0.22 cm, stage 3 about 40 % cheaper; 70 gave 0.37 cm.
    tv_stein_probes : int
        Noise probes of the Stein correction of F along depth
        (:func:`polish_by_tv_fit`); 0 ranks the depths by F alone.
    tv_depth_along_ray : bool
        Stage 3's depth moves follow the ray from the scene's centre through
        the current point (:func:`along_ray`) rather than a line of constant
        x and z, so that a step in depth does not undo the x found before it.
    tv_final_rounds, tv_final_wall_shape :
        Coordinate rounds of F after ``tv_rounds`` (``tv_mesh_rounds``), on a
        wall grid of the full width (capped at the measurement's): 52 rows ×
        126 columns. The 52 × 52 grid of the rounds before barely
        determines x: on blobs at 1e6 (full size) F changes by less than
        0.15 % over 6 mm in x where 2 mm in y or z change it by 15–100 %,
        and on a noise-free capture of it F is lowest 2 mm off the truth
        (x −1.1, y −1.7 mm) on 52 × 52 but at the truth on the full 126 ×
        126 wall. The columns carry x: from the 52 × 52 estimate of blobs
        at 1e6 (x −3.5 mm) a local search on 52 × 126 ended at x −0.6 mm, on
        126 × 52 at −4.0 mm. One fit there costs about twice one on 52 × 52
        (BᵀB); the round adds about 15 % to the localization. For the chair
        (examples/chair, full size, mushroom 1e6) it took the PSNR at the
        estimate from 3.83 to 1.29 dB below the truth's (0.17 → 0.27 cm off,
        dz +0.16 → +0.07 cm). The round runs twice: the estimate and the
        truth often lie along a diagonal valley of F (x with depth; letters
        at 1e6: F falls all the way along the line between them while x
        alone changes it by < 0.3 %), which coordinate steps follow only a
        zig-zag at a time. On 16 full-size captures (four scenes, 1e5 and
        1e6, noise seeds 0 and 1) the second pass took the mean
        localization error from 0.22 to 0.19 cm and the mean PSNR at the
        estimate from 1.36 to 1.05 dB below the truth's (within 1 dB: 10
        against 9 of 16), for 15 more fits (about 5 s) per job. A second
        pass at half the spans gave 5 of 8 on seed 0 (mean −1.03 dB).
    tv_lattice_hop, tv_lattice_iterations :
        After the final rounds, compare F at the estimate with F one scene
        patch row above and below it (:func:`lattice_step`: the occluder
        move that shifts the shadow pattern by one patch, 4.9 mm in z for
        ``nature2019``), each fit converged from a cold start
        (``tv_lattice_iterations`` FISTA iterations); where a neighbour is
        lower, the final rounds run again from it and the result is kept if
        its converged F is lower than the estimate's. F has local minima
        one patch apart, where the reconstruction's patches line up with
        the scene again, and every round of stage 3 searches z over ± 2 mm
        only: a z error of a whole patch row from stage 2 stays. Measured
        on ten full-size captures (see README, Accuracy): letters at 1e5
        with noise seed 1 had stage 2's valley floors at z +4.5 to +5.8 mm
        and ended z +4.5 mm off (−5.33 dB); there F one row below is 0.9 %
        lower, and on the nine others both neighbours are higher (by 0.6 %
        to 83 %). The same check in x would not be safe: x neighbours differ
        from the estimate by 0.0–0.5 % only (the translation symmetry) and
        one of them is lower on a capture whose x is right (letters at 1e6,
        seed 1, x +0.2 mm: the hop would lose 4.7 dB more).
    evidence_polish : bool
        Run stage 4 (:func:`polish_by_evidence`) after stage 3: Nelder–Mead
        on the evidence of the position, the scene integrated out under a
        Gaussian smoothness prior (:mod:`periscope.engine.evidence`).
    evidence_wall_shape, evidence_subsamples, evidence_mesh_subsamples :
        Its grids (the scene grid is the setup's): the full-width wall of
        stage 3's final rounds, 4 × 4 exact-area cells per patch for the
        plate and 8 × 8 point samples for the ray-cast occluders.
    evidence_smoothness : float
        ε of the prior's precision ∇ᵀ∇ + ε I (correlations over about
        ε^{-1/2} patches). On 16 full-size captures, ε = 0.01, 0.1 and 1
        all made the truth more likely than stage 3's estimate, except ε = 1
        on rocket at 1e6 (α set at each point there; see README, Accuracy).
    evidence_simplex, evidence_tolerance, evidence_max_evaluations :
        The first simplex's steps (m in x, y, z), the size (m) at which the
        simplex stops and the cap on evaluations (about 70 are used).
    evidence_grid_follows, evidence_refine_follows : bool
        Evaluate the evidence of the first pass (of the refinement) at each
        point on the scene grid carried along with the occluder
        (:func:`follow_occluder`) instead of the setup's fixed grid. Off by
        default. On the fixed grid −2 log p ripples along x by thousands
        with a period of one patch's shadow (5.1 mm for ``nature2019``),
        by how well the scene's edges line up with the patches; on the
        moving grid it is a smooth bowl, but the field's edges move with it
        and the shadows' x no longer pins anything but the radiometry: in
        the benchmark the moving grid lost blobs 1e6 (6.8 mm off, −6.8 dB)
        and coffee 1e6 (−1.4 dB) (see README, Accuracy).
    evidence_refine_misfit, evidence_refine_columns :
        Where the fit at the end of the first pass leaves χ²/ν (the misfit
        of :meth:`~periscope.engine.evidence.SceneEvidence.misfit`) above
        ``evidence_refine_misfit`` in some channel, the scene has detail its
        patches cannot hold and the evidence is biased by it; stage 4 then
        runs again on a scene grid with ``evidence_refine_columns`` times
        the columns (x, the weak axis), from the first pass's end and from
        stage 3's estimate, keeping the more likely end. 1 turns it
        off. At the truth on 16 full-size captures χ²/ν was 1.03–1.3 except
        on the rocket photograph (3.1 at 1e6 photons), letters at 1e6 (3.4,
        red) and bars at 1e6 (2.0, blue). For the flat plate only: with
        the ray-cast transport of a mesh (8 × 8 point samples per patch) the
        visibility's own error shows in the misfit (the chair with the
        mushroom, 2.02, 2.03, 1.63 at the truth, against 1.14, 1.03, 1.07
        with the plate), and more scene columns do not reduce it.
    evidence_refine_move : float
        The second pass also runs (flat plate only) where the first pass
        moved the estimate along x by more than this many periods of its
        ripple, one patch's shadow (:func:`lattice_step`; 5.1 mm for
        ``nature2019``). Past half a period it has crossed a crest of the
        ripple: stage 3 and the 29 × 36 evidence then favour different
        basins, which the coarse grid cannot settle. On the rocket
        photograph at 1e5 (seeds 0 and 1) the first pass moved 1.04 and
        0.92 periods, to 4.0 and 3.8 mm off in x (−2.1 and −1.5 dB), where
        the fit's misfit (1.14) gave no sign; the second pass ends 0.1 and
        0.2 mm off in x (0.04 and 0.03 cm in all, −0.34 and +0.05 dB). Of
        the benchmark's 32 captures, 25 moved 0.37 periods or less; on the
        others (coffee 1e5 0.73 and 0.51, bars 1e5 0.54, rocket 1e6 0.60
        and 0.59) the second pass kept or bettered the first's image. ∞
        turns it off; 0 runs it wherever the first pass moved.
    evidence_max_move : float
        Stage 4 is a local refinement of stage 3's estimate: where its end
        lies farther from that estimate than this many periods of the patch
        lattice along x (:func:`lattice_step`; 2 × 5.1 mm for
        ``nature2019``), the evidence's model does not hold there and stage
        3's estimate is kept. On the benchmark's 32 captures stage 4 moved
        at most 0.76 cm (1.5 periods, the rocket at 1e5); under unmodelled
        detail it ran away: a wall albedo varying by ± 10 % took it from
        1.44 to 22.6 cm off, a 12-mm stand instead of 7 mm from 0.08 to
        1.29 cm (``periscope bench mismatch``, mushroom 1e6).
    evidence_refine_blas_threads : int
        BLAS threads of that second pass (the rest of the search runs on
        one): its BᵀB and Cholesky factors of 2,088 × 2,088 take 0.89 s per
        evaluation on two threads against 1.44 s on one (quiet 2-core
        machine); the transport kernel never runs beside them.
    difference : bool
        Apply the vertical difference (background cancellation).
    """

    coarse_points: tuple[int, int, int] = (5, 5, 5)
    coarse_kappa: float = 0.75
    refine_spans: tuple[float, ...] = (0.1, 0.05, 0.025)
    refine_kappas: tuple[float, ...] = (0.5, 0.2, 0.05)
    refine_points: int = 11
    axis_order: str = "xzy"
    max_rank: int = 10
    wall_shape: tuple[int, int] | None = (42, 42)
    scene_shape: tuple[int, int] | None = (15, 18)
    subsamples: int | None = 2
    combine: str = "mean"
    polish: bool = True
    valley: bool = True
    valley_step: float = 0.03
    valley_rounds: tuple[tuple[float, int], ...] = ((0.015, 7), (0.005, 5))
    valley_wall_shape: tuple[int, int] | None = (42, 42)
    valley_scene_shape: tuple[int, int] | None = (15, 18)
    valley_subsamples: int | None = 2
    valley_mesh_subsamples: int | None = 4
    valley_fine_step: float = 0.01
    valley_fine_span: float = 0.03
    valley_fine_scene_shape: tuple[int, int] | None = (22, 27)
    valley_fine_rounds: tuple[tuple[float, int], ...] = ((0.008, 5), (0.0025, 5), (0.0008, 5))
    polish_rounds: tuple[tuple[tuple[float, float, float], int, str], ...] = ()
    polish_wall_shape: tuple[int, int] | None = (63, 63)
    polish_subsamples: int | None = 4
    polish_mu: float = 1e-3
    tv_polish: bool = True
    tv_rounds: tuple[tuple[tuple[float, float, float], int, str], ...] = (
        ((0.02, 0.0, 0.0), 21, "x"),
        ((0.002, 0.004, 0.002), 5, "xzy"),
    )
    tv_mesh_rounds: tuple[tuple[tuple[float, float, float], int, str], ...] = (
        ((0.02, 0.0, 0.0), 21, "x"),
        ((0.002, 0.004, 0.002), 5, "xzy"),
        ((0.0008, 0.0015, 0.0008), 5, "xzy"),
    )
    tv_wall_shape: tuple[int, int] | None = (52, 52)
    tv_subsamples: int | None = 4
    tv_mesh_wall_shape: tuple[int, int] | None = (42, 42)
    tv_mesh_subsamples: int | None = 8
    tv_lambda: float = 1e-3
    tv_iterations: int = 50
    tv_inner_iterations: int = 3
    tv_stein_probes: int = 2
    tv_depth_along_ray: bool = True
    tv_final_rounds: tuple[tuple[tuple[float, float, float], int, str], ...] = (
        ((0.003, 0.004, 0.002), 5, "xzy"),
    ) * 2
    tv_final_wall_shape: tuple[int, int] = (52, 126)
    tv_lattice_hop: bool = True
    tv_lattice_iterations: int = 300
    evidence_polish: bool = True
    evidence_wall_shape: tuple[int, int] = (52, 126)
    evidence_subsamples: int | None = 4
    evidence_mesh_subsamples: int | None = 8
    evidence_smoothness: float = 0.1
    evidence_simplex: tuple[float, float, float] = (0.001, 0.0015, 0.001)
    evidence_grid_follows: bool = False
    evidence_refine_follows: bool = False
    evidence_refine_misfit: float = 1.5
    evidence_refine_move: float = 0.5
    evidence_max_move: float = 2.0
    evidence_refine_columns: int = 2
    evidence_refine_blas_threads: int = 2
    evidence_tolerance: float = 2e-5
    evidence_max_evaluations: int = 150
    difference: bool = True


@dataclass(frozen=True)
class OccluderEstimate:
    """Where the occluder's anchor is, and how the search got there.

    Attributes
    ----------
    position : (x, y, z)
        The estimate, metres (stage 2 when run, else the combined stage 1).
    per_channel : list of (x, y, z)
        Stage-1 estimates of the R, G, B channels.
    subspace_position : (x, y, z)
        The combined stage-1 estimate.
    landscape : dict
        ``coarse`` (grid axes and scores per channel), ``rounds`` (the score
        along each refined axis) and ``polish`` (residual along each axis).
    """

    position: tuple[float, float, float]
    per_channel: list[tuple[float, float, float]]
    subspace_position: tuple[float, float, float]
    landscape: dict = field(default_factory=dict)
    evaluations: int = 0


def at_most(shape: tuple[int, int], limit: tuple[int, int]) -> tuple[int, int]:
    """``shape`` capped at ``limit`` along each axis."""
    return (min(shape[0], limit[0]), min(shape[1], limit[1]))


def _stage_setup(
    setup: Setup, wall: tuple[int, int] | None, scene: tuple[int, int] | None, sub: int | None
) -> Setup:
    """The setup on a stage's reduced grids, each capped at the setup's own."""
    s = setup
    if wall is not None:
        s = s.with_wall_shape(at_most(wall, setup.wall.shape))
    if scene is not None:
        s = s.with_scene_shape(at_most(scene, setup.scene.shape))
    if sub is not None:
        s = s.with_subsamples(min(sub, setup.scene.subsamples))
    return s


def block_resize(y: NDArray, shape: tuple[int, int]) -> NDArray[np.float64]:
    """Resize a measurement (rows, cols, C) to ``shape`` by area averaging."""
    from periscope.engine.scene_io import resize_area

    return resize_area(np.asarray(y, dtype=np.float64), shape)


def _valid(setup: Setup, p: NDArray) -> bool:
    tris = setup.occluder.triangles(p)
    return bool(tris[..., 1].min() > 0.0 and tris[..., 1].max() < setup.wall.distance)


def _projected_data(
    y: NDArray, wall_shape: tuple[int, int], difference: bool
) -> tuple[NDArray[np.float64], NDArray]:
    """What every candidate's score needs of the measurement y (M, C).

    With d = P D_v y (:func:`background_model`): ‖d_c‖² per channel (C,)
    and D_vᵀd (M, C) in float32 (:func:`back_project`), from which
    Bᵀd = Aᵀ(D_vᵀd) for each candidate's A.
    """
    d = background_model(y, wall_shape, difference=difference)
    norm2 = np.maximum((d**2).sum(axis=0), 1e-300)
    return norm2, back_project(d, wall_shape, difference=difference)


class _Scorer:
    """Evaluates the subspace score of equation 2 for batches of candidates."""

    def __init__(self, setup: Setup, y: NDArray, schedule: SearchSchedule) -> None:
        self.setup = setup
        self.model = TransportModel(setup)
        self.schedule = schedule
        yr = block_resize(y, setup.wall.shape).reshape(-1, y.shape[2])
        self.difference = schedule.difference
        self.d_norm2, self.back = _projected_data(yr, setup.wall.shape, self.difference)
        self.evaluations = 0

    def scores(self, positions: NDArray, kappa: float) -> NDArray[np.float64]:
        """Scores (C, channels) of anchor positions (C, 3); −inf where invalid."""
        out = np.full((len(positions), self.back.shape[1]), -np.inf)
        ok = [i for i, p in enumerate(positions) if _valid(self.setup, p)]
        for i, a in zip(ok, self.model.iter_matrices(positions[ok]), strict=True):
            out[i] = self._score(a, kappa)
        self.evaluations += len(ok)
        return out

    def _score(self, a: NDArray, kappa: float) -> NDArray:
        gram = background_gram(a, self.setup.wall.shape, difference=self.difference)
        n = gram.shape[0]
        k = min(self.schedule.max_rank, n)
        w, v = top_eigenpairs(gram, k)
        sv = np.sqrt(np.maximum(w, 0.0))
        keep = sv >= kappa * sv[0]
        bd = (a.T @ self.back).astype(np.float64)  # Bᵀd = Aᵀ D_vᵀ d (d = P d)
        proj = v[:, keep].T @ bd / sv[keep, None]  # U_Kᵀ d, (K, channels)
        return (proj**2).sum(axis=0) / self.d_norm2


def top_eigenpairs(gram: NDArray, k: int) -> tuple[NDArray, NDArray]:
    """The k largest eigenvalues (descending) and eigenvectors of a symmetric PSD matrix.

    Lanczos (ARPACK through :func:`scipy.sparse.linalg.eigsh`, started from
    the row sums, so the result does not depend on a random draw) where k is
    small against N: on the search's 270 × 270 Gram matrices it costs a
    third of LAPACK's subset solver (1.0 against 3.5 ms, eigenvalues and
    vectors equal to 1e-15), which has to tridiagonalize the whole matrix.
    LAPACK otherwise.
    """
    n = gram.shape[0]
    if n > 3 * k + 10:
        w, v = scipy.sparse.linalg.eigsh(gram, k=k, which="LA", tol=1e-10, v0=gram.sum(axis=1))
    else:
        w, v = scipy.linalg.eigh(gram, subset_by_index=[n - k, n - 1])
    order = np.argsort(w)[::-1]
    return w[order], v[:, order]


def _axis_candidates(
    centre: NDArray, axis: int, span: float, n: int, box, ray_centre: NDArray | None = None
) -> NDArray:
    """``n`` points over ± ``span`` along ``axis`` through ``centre``, clipped to ``box``.

    With ``ray_centre``, the points of the depth axis (1) lie on the ray from
    ``ray_centre`` through ``centre`` (:func:`along_ray`) instead of on a line
    of constant x and z.
    """
    lo, hi = box[axis]
    values = np.linspace(centre[axis] - span, centre[axis] + span, n)
    values = np.unique(np.clip(values, lo, hi))
    return np.array([_moved(centre, axis, float(v), ray_centre) for v in values])


def _moved(
    p: NDArray, axis: int, value: float, ray_centre: NDArray | None = None
) -> NDArray[np.float64]:
    """``p`` with coordinate ``axis`` set to ``value`` (a new array); with
    ``ray_centre``, a depth (axis 1) move keeps to the ray from it (:func:`along_ray`)."""
    if axis == 1 and ray_centre is not None:
        return along_ray(p, ray_centre, value)
    q = np.array(p, dtype=np.float64)
    q[axis] = value
    return q


def localize_occluder(
    setup: Setup,
    measurement: NDArray,
    *,
    schedule: SearchSchedule | None = None,
    progress: ProgressFn | None = None,
) -> OccluderEstimate:
    """Estimate the occluder's anchor position from a measurement.

    Parameters
    ----------
    setup : Setup
        Geometry; its ``[search]`` box bounds the anchor.
    measurement : ndarray, (rows, cols, channels)
        The wall image at the setup's wall grid (or any grid: it is
        area-resized to each stage's grid).
    schedule : SearchSchedule, optional
    progress : callable, optional
        ``progress(stage, fraction)`` with stage "coarse", "refine", "valley",
        "polish", "tv".

    Returns
    -------
    OccluderEstimate

    Notes
    -----
    BLAS runs single-threaded during the search: its matrices are small and
    alternate with the OpenCL kernel's own threads, and a multi-threaded
    OpenBLAS spinning beside them was measured up to 45× slower on a loaded
    2-core machine.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _localize(setup, measurement, schedule or SearchSchedule(), progress)


def _localize(
    setup: Setup, measurement: NDArray, schedule: SearchSchedule, progress: ProgressFn | None
) -> OccluderEstimate:
    y = np.asarray(measurement, dtype=np.float64)
    if y.ndim != 3:
        raise InputError(f"measurement must be (rows, cols, channels), got shape {y.shape}")
    box = (setup.search.x, setup.search.y, setup.search.z)
    stage = _stage_setup(setup, schedule.wall_shape, schedule.scene_shape, schedule.subsamples)
    scorer = _Scorer(stage, y, schedule)
    nch = y.shape[2]
    report = progress or (lambda stage_name, fraction: None)

    # coarse joint grid
    axes = [np.linspace(lo, hi, n) for (lo, hi), n in zip(box, schedule.coarse_points, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    report("coarse", 0.0)
    coarse = scorer.scores(grid, schedule.coarse_kappa)
    if not np.isfinite(coarse).any():
        raise InputError("no position in the [search] box keeps the occluder between the planes")
    report("coarse", 1.0)
    landscape: dict = {
        "coarse": {
            "x": axes[0].tolist(),
            "y": axes[1].tolist(),
            "z": axes[2].tolist(),
            "scores": coarse.T.reshape(nch, *schedule.coarse_points).tolist(),
        },
        "rounds": [],
    }

    # coordinate-wise refinement per channel
    per_channel = []
    total = nch * len(schedule.refine_spans) * len(schedule.axis_order)
    step = 0
    for c in range(nch):
        current = grid[int(np.argmax(coarse[:, c]))].copy()
        for r, (span, kappa) in enumerate(
            zip(schedule.refine_spans, schedule.refine_kappas, strict=True)
        ):
            for axis_name in schedule.axis_order:
                axis = AXES[axis_name]
                cands = _axis_candidates(current, axis, span, schedule.refine_points, box)
                sc = scorer.scores(cands, kappa)[:, c]
                if np.isfinite(sc).any():
                    current = cands[int(np.argmax(sc))].copy()
                landscape["rounds"].append(
                    {
                        "channel": c,
                        "round": r,
                        "axis": axis_name,
                        "values": cands[:, axis].tolist(),
                        "scores": np.where(np.isfinite(sc), sc, np.nan).tolist(),
                    }
                )
                step += 1
                report("refine", step / total)
        per_channel.append(current)
    pc = np.array(per_channel)
    combined = np.median(pc, axis=0) if schedule.combine == "median" else pc.mean(axis=0)
    evaluations = scorer.evaluations

    position = combined
    valley_sub = (
        schedule.valley_subsamples
        if setup.occluder.is_flat_plate
        else schedule.valley_mesh_subsamples
    )
    if schedule.polish and schedule.valley:
        valley_setup = _stage_setup(
            setup, schedule.valley_wall_shape, schedule.valley_scene_shape, valley_sub
        )
        rescan = schedule.valley_fine_span > 0 and valley_setup.scene.shape != setup.scene.shape
        share = 0.6 if rescan else 1.0
        position, valley_trace, n_eval = scan_valley(
            valley_setup,
            y,
            position,
            schedule=schedule,
            progress=lambda name, f: report(name, share * f),
        )
        landscape["valley"] = valley_trace
        evaluations += n_eval
        if rescan:
            fine_setup = _stage_setup(
                setup, schedule.valley_wall_shape, schedule.valley_fine_scene_shape, valley_sub
            )
            depth = float(position[1])
            position, rescan_trace, n_eval = scan_valley(
                fine_setup,
                y,
                position,
                schedule=schedule,
                step=schedule.valley_fine_step,
                depth_range=(
                    depth - schedule.valley_fine_span - 1e-9,
                    depth + schedule.valley_fine_span + 1e-9,
                ),
                rounds=schedule.valley_fine_rounds,
                progress=lambda name, f: report(name, share + (1 - share) * f),
            )
            landscape["valley_rescan"] = rescan_trace
            evaluations += n_eval
    if schedule.polish and schedule.polish_rounds:
        polish_setup = _stage_setup(
            setup, schedule.polish_wall_shape, None, schedule.polish_subsamples
        )
        position, polish_trace, n_eval = polish_position(
            polish_setup, y, position, schedule=schedule, progress=report
        )
        landscape["polish"] = polish_trace
        evaluations += n_eval
    if schedule.polish and schedule.tv_polish:
        if setup.occluder.is_flat_plate:
            tv_wall, tv_sub = schedule.tv_wall_shape, schedule.tv_subsamples
        else:
            tv_wall, tv_sub = schedule.tv_mesh_wall_shape, schedule.tv_mesh_subsamples
        tv_setup = _stage_setup(setup, tv_wall, None, tv_sub)
        alternatives = [
            np.asarray(t["position"])
            for t in landscape.get("valley_rescan", [])
            if np.isfinite(t["residual"])
        ]
        position, tv_trace, n_eval = polish_by_tv_fit(
            tv_setup, y, position, schedule=schedule, progress=report, alternatives=alternatives
        )
        landscape["tv"] = tv_trace
        evaluations += n_eval
    if schedule.polish and schedule.evidence_polish:
        sub = (
            schedule.evidence_subsamples
            if setup.occluder.is_flat_plate
            else schedule.evidence_mesh_subsamples
        )
        evidence_wall = at_most(schedule.evidence_wall_shape, y.shape[:2])
        evidence_setup = _stage_setup(setup, evidence_wall, None, sub)
        position, evidence_trace, n_eval = polish_by_evidence(
            evidence_setup, y, position, schedule=schedule, progress=report
        )
        landscape["evidence"] = evidence_trace
        evaluations += n_eval
    return OccluderEstimate(
        position=_tuple3(position),
        per_channel=[_tuple3(p) for p in pc],
        subspace_position=_tuple3(combined),
        landscape=landscape,
        evaluations=evaluations,
    )


def _tuple3(p: NDArray | Sequence[float]) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


class _Criterion(abc.ABC):
    """A misfit to minimize over anchor positions (lower is better).

    Holds what every criterion needs: the stage's setup and transport model,
    the measurement area-resized to the stage's wall grid, (rows, cols, C),
    the count of transport evaluations, and the top eigenvector of the last
    position's Gram matrix: successive positions are millimetres apart, so
    each power iteration for σ₁ starts from the previous one's vector.
    """

    def __init__(self, setup: Setup, y: NDArray, difference: bool) -> None:
        self.setup = setup
        self.model = TransportModel(setup)
        self.y = block_resize(y, setup.wall.shape)
        self.difference = difference
        self.evaluations = 0
        self.top = np.ones(setup.scene.size)

    def values(
        self, positions: NDArray, on_each: Callable[[], None] | None = None
    ) -> NDArray[np.float64]:
        """The misfit at each anchor position (C, 3); +inf where the occluder is invalid.

        ``on_each()`` is called after each valid position's fit.
        """
        return self._at_valid(positions, self._value, 1, on_each)[:, 0]

    def _at_valid(
        self,
        positions: NDArray,
        fit: Callable[[NDArray], float | tuple[float, ...]],
        width: int,
        on_each: Callable[[], None] | None = None,
    ) -> NDArray[np.float64]:
        """``fit(A(p))`` (``width`` numbers) at each position, (C, width); +inf where invalid.

        ``on_each()`` is called after each valid position's fit.
        """
        out = np.full((len(positions), width), np.inf)
        ok = [i for i, p in enumerate(positions) if _valid(self.setup, p)]
        # the device computes the next matrices while the host evaluates these
        for i, a in zip(ok, self.model.iter_matrices(positions[ok]), strict=True):
            out[i] = fit(a)
            if on_each is not None:
                on_each()
        self.evaluations += len(ok)
        return out

    @abc.abstractmethod
    def _value(self, a: NDArray) -> float:
        """The misfit for one transport matrix A (M, N) on the stage's grids."""


class _TVFitCriterion(_Criterion):
    """F(p) of stage 3: the data misfit of the TV-regularized, non-negative fit, over channels.

    Each channel's relative misfit is weighted by :func:`channel_weights`
    (its misfit then counts in units of its own noise variance).
    Successive evaluations warm-start FISTA from the previous images (the
    positions of a line search are millimetres apart). :meth:`values` adds
    ``depth_slope``·y, the linear depth trend of the Stein correction
    (:func:`polish_by_tv_fit`), zero until it is set.
    """

    def __init__(
        self,
        setup: Setup,
        y: NDArray,
        lam: float,
        difference: bool,
        *,
        iterations: int = 300,
        inner_iterations: int = 10,
        probes: int = 0,
        seed: int = 0,
    ) -> None:
        super().__init__(setup, y, difference)
        self.lam = float(lam)
        self.iterations = int(iterations)
        self.inner_iterations = int(inner_iterations)
        self.warm: NDArray | None = None
        self.depth_slope = 0.0
        # the same noise probes at every position: the Stein terms of nearby
        # positions then differ by the model's change, not by the draw
        self.probes = np.random.default_rng(seed).standard_normal((int(probes), *self.y.shape))
        # σ per channel of the pixel noise on the stage's wall grid, from the
        # measurement alone (a model fit's residual would count mismatch as noise)
        self.noise = estimate_noise_sigma(self.y)
        self.weights = channel_weights(self.y, self.noise, difference)

    def values(
        self, positions: NDArray, on_each: Callable[[], None] | None = None
    ) -> NDArray[np.float64]:
        """F + ``depth_slope``·y at each anchor position (C, 3); +inf where invalid."""
        return super().values(positions, on_each) + self.depth_slope * np.asarray(positions)[:, 1]

    def stein_terms(
        self, positions: NDArray, on_each: Callable[[], None] | None = None
    ) -> tuple[NDArray, NDArray]:
        """F and its Monte-Carlo Stein term 2 tr(J Σ)/‖d‖² at each position (+inf where invalid)."""
        both = self._at_valid(positions, lambda a: self._fit(a, with_probes=True), 2, on_each)
        return both[:, 0], both[:, 1]

    def _value(self, a: NDArray) -> float:
        return self._fit(a, with_probes=False)[0]

    def _fit(self, a: NDArray, *, with_probes: bool) -> tuple[float, float]:
        nch = self.y.shape[2]
        system = NormalSystem.build(
            a, self.setup.wall.shape, difference=self.difference, spectrum=False, top=self.top
        )
        data = [system.channel(self.y[:, :, c]) for c in range(nch)]
        rhs = np.stack([d.rhs for d in data], axis=1)
        probe_rhs = []
        if with_probes:
            for z in self.probes:
                probe_rhs.append(
                    np.stack(
                        [
                            system.channel_at_scale(self.noise[c] * z[:, :, c], d.scale).rhs
                            for c, d in enumerate(data)
                        ],
                        axis=1,
                    )
                )
        copies = 1 + len(probe_rhs)
        # the perturbed problems share G: one batch, one G·X per iteration
        batch = np.concatenate([rhs, *[rhs + h for h in probe_rhs]], axis=1)
        x0 = None if self.warm is None else np.tile(self.warm, (1, copies))
        result = solve_tv_normal(
            system.gram32,  # G·X in single precision, as in reconstruct_scene
            batch,
            np.full(nch * copies, self.lam),
            self.setup.scene.shape,
            lipschitz=2.0,
            x0=x0,
            nonneg=True,
            max_iter=self.iterations,
            tol=1e-6,
            inner_iter=self.inner_iterations,
        )
        images = result.images.reshape(-1, nch * copies)
        self.warm = images[:, :nch]
        w = self.weights
        misfit = sum(
            w[c] * system.residual(images[:, c], d) / max(d.dd, 1e-300) for c, d in enumerate(data)
        )
        stein = 0.0
        for k, h in enumerate(probe_rhs, start=1):
            change = images[:, k * nch : (k + 1) * nch] - images[:, :nch]
            stein += sum(
                w[c] * 2.0 * float(h[:, c] @ change[:, c]) / max(d.dd, 1e-300)
                for c, d in enumerate(data)
            )
        return float(misfit), stein / max(len(probe_rhs), 1)


def channel_weights(y: NDArray, noise: NDArray, difference: bool = True) -> NDArray[np.float64]:
    """Weights w_c of the channels' relative misfits in F, mean 1.

    .. math::

        w_c \\propto \\lVert d_c \\rVert^2 / \\hat\\sigma_c^2, \\qquad
        \\sum_c w_c \\frac{\\lVert B \\hat g_c - d_c \\rVert^2}{\\lVert d_c \\rVert^2}
        \\propto \\sum_c \\frac{\\lVert B \\hat g_c - d_c \\rVert^2}{\\hat\\sigma_c^2},

    d_c = P D_v y_c the channel's projected data and σ̂_c its pixel noise
    (both on the stage's wall grid): the Gaussian log-likelihood summed
    over channels, in which a channel counts by its signal-to-noise ratio.
    Unweighted, a dim channel's misfit, mostly its own noise, counted as
    much as a bright one's (on 18 full-size captures the weighting took
    mushroom at 1e6 from 1.7 to 0.5 mm and coffee at 1e6 from 2.7 to
    1.4 mm; on 16 captures of another noise seed as many images stayed
    within 1 dB of the truth's as without it: README, Accuracy). Where σ̂
    is not positive for every channel, the weights are all 1.

    Parameters
    ----------
    y : ndarray, (rows, cols, C)
        The measurement on the stage's wall grid.
    noise : ndarray, (C,)
        σ̂_c, in y's units.
    difference : bool
        Whether d is taken after the vertical difference (equation 7).
    """
    rows, cols, nch = y.shape
    d = background_model(y.reshape(-1, nch), (rows, cols), difference=difference)
    var = np.asarray(noise, dtype=np.float64) ** 2
    if not np.all(var > 0):
        return np.ones(nch)
    w = (d**2).sum(axis=0) / var
    return w / w.mean()


class _ResidualCriterion(_Criterion):
    """R(p) of stage 2: regularized least-squares misfit, summed over channels."""

    def __init__(self, setup: Setup, y: NDArray, mu: float, difference: bool) -> None:
        super().__init__(setup, y, difference)
        yr = self.y.reshape(-1, self.y.shape[2])
        self.dd, self.back = _projected_data(yr, setup.wall.shape, difference)
        rows, cols = setup.scene.shape
        g = gradient(np.eye(setup.scene.size).reshape(rows, cols, -1)).reshape(-1, rows * cols)
        self.penalty = mu * (g.T @ g)

    def _value(self, a: NDArray) -> float:
        gram = background_gram(a, self.setup.wall.shape, difference=self.difference)
        s2 = largest_eigenvalue(gram, start=self.top, rtol=1e-9)
        h = (a.T @ self.back).astype(np.float64) / np.sqrt(s2)  # Bᵀd = Aᵀ D_vᵀ d
        gram *= 1.0 / s2
        gram += self.penalty
        # the transpose of the symmetric matrix is Fortran-ordered: no copy for LAPACK
        factor = scipy.linalg.cho_factor(gram.T, overwrite_a=True, check_finite=False)
        sol = scipy.linalg.cho_solve(factor, h, check_finite=False)
        fit = np.einsum("nc,nc->c", h, sol)
        return float(np.sum((self.dd - fit) / self.dd))


def scene_centre(setup: Setup) -> NDArray[np.float64]:
    """Centre of the scene region (x, 0, z), metres: the origin of the depth rays."""
    return np.array([np.mean(setup.scene.x_range), 0.0, np.mean(setup.scene.z_range)])


def along_ray(p: NDArray, centre: NDArray, depth: float) -> NDArray[np.float64]:
    """The point at distance ``depth`` from the scene on the ray from ``centre`` through ``p``.

    Moving the occluder along this ray keeps its shadow, as lit from the
    middle of the hidden scene, in place on the wall: the direction the
    residual's valley runs in.
    """
    return centre + (np.asarray(p, dtype=np.float64) - centre) * (depth / float(p[1] - centre[1]))


def scan_valley(
    setup: Setup,
    measurement: NDArray,
    start: NDArray | Sequence[float],
    *,
    schedule: SearchSchedule | None = None,
    step: float | None = None,
    depth_range: tuple[float, float] | None = None,
    rounds: Sequence[tuple[float, int]] | None = None,
    progress: ProgressFn | None = None,
) -> tuple[NDArray, list[dict], int]:
    """Follow the residual's valley along depth and return its lowest point.

    The residual R(p) (stage 2, module docstring) is sharply determined
    across the ray from the scene's centre through the occluder and weakly,
    with local minima, along it. From ``start`` the scan steps the depth y
    by ``step`` (default ``valley_step``) towards both ends of
    ``depth_range`` (default: the ``[search]`` box's y), carrying
    the current point along the ray to the new depth and re-minimizing R
    over (x, z) there (``rounds``, default ``valley_rounds``; parabolic
    steps); the point with
    the lowest R over all depths is returned, with the trace of
    (depth, position, residual) and the number of evaluations.
    """
    schedule = schedule or SearchSchedule()
    crit = _ResidualCriterion(setup, measurement, schedule.polish_mu, schedule.difference)
    box = (setup.search.x, setup.search.y, setup.search.z)
    centre = scene_centre(setup)
    step = schedule.valley_step if step is None else float(step)
    lo, hi = box[1]
    if depth_range is not None:
        lo, hi = max(lo, depth_range[0]), min(hi, depth_range[1])
    xz_rounds = tuple(schedule.valley_rounds if rounds is None else rounds)
    n_steps = int(np.floor((hi - lo) / step)) + 2
    done = 0

    def refine(p: NDArray) -> tuple[NDArray, float]:
        p = p.copy()
        for span, points in xz_rounds:
            for axis in (0, 2):
                p[axis] = _line_minimum(crit, p, axis, span, points, box)[0]
        return p, float(crit.values(p[None, :])[0])

    def visit(p: NDArray) -> tuple[NDArray, float]:
        nonlocal done
        q, r = refine(p)
        trace.append({"depth": float(q[1]), "position": q.tolist(), "residual": r})
        done += 1
        if progress is not None:
            progress("valley", min(done / n_steps, 1.0))
        return q, r

    trace: list[dict] = []
    first = np.asarray(start, dtype=np.float64).copy()
    first[1] = float(np.clip(first[1], lo, hi))
    origin, _ = visit(first)
    for direction in (1.0, -1.0):
        p = origin
        while True:
            depth = float(p[1]) + direction * step
            if depth < lo - 1e-9 or depth > hi + 1e-9:
                break
            q = along_ray(p, centre, depth)
            if not _valid(setup, q):
                break
            p, _ = visit(q)
    if progress is not None:
        progress("valley", 1.0)
    trace.sort(key=lambda t: t["depth"])
    finite = [t for t in trace if np.isfinite(t["residual"])]
    if not finite:
        return first, trace, crit.evaluations
    best = min(finite, key=lambda t: t["residual"])
    return np.asarray(best["position"]), trace, crit.evaluations


def polish_position(
    setup: Setup,
    measurement: NDArray,
    start: NDArray | Sequence[float],
    *,
    schedule: SearchSchedule | None = None,
    progress: ProgressFn | None = None,
) -> tuple[NDArray, list[dict], int]:
    """Stage 2: coordinate search of R(p) around ``start`` (see module docstring).

    Returns the position, the trace of residuals along each searched axis and
    the number of transport evaluations.
    """
    schedule = schedule or SearchSchedule()
    crit = _ResidualCriterion(setup, measurement, schedule.polish_mu, schedule.difference)
    return _coordinate_search(crit, setup, start, schedule.polish_rounds, "polish", progress)


def polish_by_tv_fit(
    setup: Setup,
    measurement: NDArray,
    start: NDArray | Sequence[float],
    *,
    schedule: SearchSchedule | None = None,
    progress: ProgressFn | None = None,
    alternatives: Sequence[NDArray] = (),
) -> tuple[NDArray, list[dict], int]:
    """Stage 3: coordinate search of the data fit of the TV-regularized, non-negative scene.

    .. math::

        F(p) = \\sum_c w_c \\lVert B(p) \\hat g_c(p) - d_c \\rVert^2 / \\lVert d_c \\rVert^2,
        \\qquad \\hat g_c(p) = \\arg\\min_{g \\ge 0}
        \\lVert B(p) g - d_c \\rVert^2 + \\lambda \\, \\mathrm{TV}(g)

    (λ = ``tv_lambda``, dimensionless, B normalized to σ₁ = 1; w_c the
    channels' weights by signal-to-noise, :func:`channel_weights`). The Tikhonov
    residual of stage 2 fits a shifted scene with negative values at the
    field's edge about as well as the true one, which leaves x a centimetre
    off on some scenes (letters, full size: 1.45 cm); non-negativity and TV
    remove that freedom, and F is lowest at the truth there. Only the data
    term counts: the objective with λ·TV added prefers positions whose
    reconstruction is blurrier (letters: 1 cm off).

    ``alternatives`` are other starting points, typically the valley's
    floor at each re-scanned depth: where R barely separates the depths
    (smooth scenes, few photons: blobs at 1e5 varies by 1.5 % over 6 cm),
    F ranks them, and the search starts from the lowest of ``start`` and
    those.

    F is biased along depth: nearer the wall the shadow is sharper, B(p)
    better conditioned, and the fit has more degrees of freedom with which
    to fit the noise, so F falls with y even past the truth at low photon
    counts (blobs at 1e5: F lowest 2.1 cm beyond the true depth, the
    fit's degrees of freedom up 37 % over those 6 cm). Stein's unbiased
    risk estimate corrects the misfit by the fit's sensitivity to the data,

    .. math::

        \\mathrm{SURE}(p) = F(p) + 2\\,\\mathrm{tr}(J_p \\Sigma)/\\lVert d \\rVert^2
        - \\mathrm{tr}\\,\\Sigma/\\lVert d \\rVert^2,

    J_p the Jacobian of the fitted data B ĝ with respect to d and Σ the
    covariance of d's noise (the last term does not depend on p). The trace
    is estimated by Monte Carlo (Ramani, Blu & Unser, IEEE TIP 17:1540,
    2008): with probes ε = P D_v n, n independent Gaussian pixel noise of
    the level σ estimated from the measurement alone
    (:func:`periscope.engine.noise.estimate_noise_sigma`), 2 tr(JΣ) ≈ 2 εᵀB(ĝ(d + ε)
    − ĝ(d)), the perturbed problems solved in the same batch as the
    channels. At the starting points (the valley's floor, a few cm of
    depth) the terms of ``tv_stein_probes`` probes are fitted by a line in
    y (:func:`depth_trend`); its slope b then enters every later
    evaluation as F(p) + b·y, so the coordinate rounds in y see the
    correction as well. Depth moves follow the ray from the scene's centre
    (``tv_depth_along_ray``). ``tv_final_rounds`` then refine on a wall
    grid of full width (``tv_final_wall_shape``), where x is
    far better determined; b carries over, the Stein term relative to ‖d‖²
    being the same on any wall grid to first order. Returns the position,
    the trace (its first entry, axis ``"start"``, holds the corrected F, the
    misfit, the Stein terms and b at the starting points; entries of the
    final rounds have ``wall``, their grid) and the number of evaluations.
    """
    schedule = schedule or SearchSchedule()

    def criterion(grid: Setup, probes: int = 0, iterations: int | None = None) -> _TVFitCriterion:
        return _TVFitCriterion(
            grid,
            measurement,
            schedule.tv_lambda,
            schedule.difference,
            iterations=schedule.tv_iterations if iterations is None else iterations,
            inner_iterations=schedule.tv_inner_iterations,
            probes=probes,
        )

    crit = criterion(setup, schedule.tv_stein_probes)
    plate = setup.occluder.is_flat_plate
    rounds = schedule.tv_rounds if plate else schedule.tv_mesh_rounds
    final_rounds = schedule.tv_final_rounds
    ray_centre = scene_centre(setup) if schedule.tv_depth_along_ray else None
    first = np.asarray(start, dtype=np.float64)
    trace: list[dict] = []
    report = progress or (lambda stage_name, fraction: None)
    # progress in fits of the rounds' grid: a starting point's fit with
    # probes costs about three, a fit on the final grid about two (BᵀB)
    n_starts = 1 + len(alternatives) if len(alternatives) else 0
    start_cost = (3.0 if schedule.tv_stein_probes > 0 else 1.0) * n_starts
    round_cost = float(sum(len(axes) * points for _, points, axes in rounds))
    final_cost = 2.0 * sum(len(axes) * points for _, points, axes in final_rounds)
    # three converged fits on the final grid, each about six of the rounds'
    hop_cost = 2.0 * 3 * 6.0 if schedule.tv_lattice_hop else 0.0
    whole = max(start_cost + round_cost + final_cost + hop_cost, 1.0)
    share, middle = start_cost / whole, (start_cost + round_cost) / whole
    last = (start_cost + round_cost + final_cost) / whole
    if len(alternatives):
        starts = np.array([first, *[np.asarray(a, dtype=np.float64) for a in alternatives]])
        order = np.argsort(starts[:, 1])
        starts = starts[order]
        done = 0

        def tick() -> None:
            nonlocal done
            done += 1
            report("tv", share * done / len(starts))

        if schedule.tv_stein_probes > 0:
            misfit, stein = crit.stein_terms(starts, on_each=tick)
            crit.depth_slope = depth_trend(starts[:, 1], stein)
        else:
            misfit = crit.values(starts, on_each=tick)
            stein = np.zeros(len(starts))
        values = misfit + crit.depth_slope * starts[:, 1]
        trace.append(
            {
                "round": -1,
                "axis": "start",
                "values": starts.tolist(),
                "residual": np.where(np.isfinite(values), values, np.nan).tolist(),
                "misfit": np.where(np.isfinite(misfit), misfit, np.nan).tolist(),
                "stein": np.where(np.isfinite(stein), stein, np.nan).tolist(),
                "depth_slope": crit.depth_slope,
            }
        )
        if np.isfinite(values).any():
            first = starts[int(np.nanargmin(np.where(np.isfinite(values), values, np.nan)))]
    position, more, n_eval = _coordinate_search(
        crit,
        setup,
        first,
        rounds,
        "tv",
        lambda name, fraction: report(name, share + (middle - share) * fraction),
        ray_centre=ray_centre,
    )
    trace += more
    final_setup, final = setup, crit
    if final_rounds:
        wall = np.asarray(measurement).shape[:2]
        final_setup = setup.with_wall_shape(at_most(schedule.tv_final_wall_shape, wall))
        final = criterion(final_setup)
        # the Stein term relative to ‖d‖² does not depend on the wall grid
        # (finer pixels: more of them, each noisier), so the slope carries over
        final.depth_slope = crit.depth_slope
        final.warm = crit.warm
        position, more, n_final = _coordinate_search(
            final,
            final_setup,
            position,
            final_rounds,
            "tv",
            lambda name, fraction: report(name, middle + (last - middle) * fraction),
            ray_centre=ray_centre,
        )
        trace += [
            dict(t, round=t["round"] + len(rounds), wall=list(final_setup.wall.shape)) for t in more
        ]
        n_eval += n_final
    if schedule.tv_lattice_hop:
        converged = criterion(final_setup, iterations=schedule.tv_lattice_iterations)
        converged.depth_slope = crit.depth_slope
        before = final.evaluations
        position, hop = hop_patch_lattice(
            converged,
            final,
            final_setup,
            position,
            final_rounds or rounds[-1:],
            ray_centre=ray_centre,
        )
        trace.append(dict(hop, round=len(rounds) + len(final_rounds)))
        n_eval += converged.evaluations + final.evaluations - before
        report("tv", 1.0)
    return position, trace, n_eval


def polish_by_evidence(
    setup: Setup,
    measurement: NDArray,
    start: NDArray | Sequence[float],
    *,
    schedule: SearchSchedule | None = None,
    progress: ProgressFn | None = None,
) -> tuple[NDArray, dict, int]:
    """Stage 4: maximize the evidence of the position, the scene integrated out.

    .. math::

        \\hat p = \\arg\\min_p \\; -2 \\log p(y \\mid p) = \\arg\\min_p \\sum_c
        \\lVert d_c - m_c B 1 \\rVert^2_{\\Sigma_c(p)^{-1}} + \\log\\det \\Sigma_c(p),

    Σ_c(p) = σ_c² I + s_c² B(p) Q⁻¹ B(p)ᵀ under a Gaussian smoothness prior
    on the scene (:class:`periscope.engine.evidence.SceneEvidence`, its
    α_c = σ_c²/s_c² calibrated at ``start``), on the setup's grids (here
    the full-width wall, ``evidence_wall_shape``; the scene grid fixed, or
    carried along with the occluder from ``start`` with
    ``evidence_grid_follows``, :func:`follow_occluder`). Nelder–Mead from
    ``start`` with a first simplex of ``evidence_simplex`` (m per axis),
    until the simplex is within ``evidence_tolerance`` (m) or after
    ``evidence_max_evaluations``; the start is one of its vertices, so the
    result is never less likely than the start. The evidence is smooth in p
    for the flat plate (exact-area visibility) and needs no warm start, so
    a simplex fits it better than coordinate rounds. For the flat plate,
    where the fit at the end leaves χ²/ν above ``evidence_refine_misfit``
    in some channel (:meth:`SceneEvidence.misfit`), or where it moved
    along x by more than ``evidence_refine_move`` periods of the patch
    lattice (:func:`lattice_step`), a second pass runs on
    ``evidence_refine_columns`` times the scene columns, from the first
    pass's end and from ``start``, and keeps the more likely end. An end
    more than ``evidence_max_move`` lattice periods from ``start`` is
    rejected and ``start`` returned (``kept_start`` in the trace). Returns
    the position, the trace (``start`` and ``end`` positions, −2 log p at
    both, the calibrated α per channel, the simplex's path, the scene grid,
    the misfit at the end, ``moved_periods`` (the first pass's move along
    x in lattice periods) and ``refined``, the second pass's own trace or
    None) and the number of evaluations of both passes.
    """
    schedule = schedule or SearchSchedule()
    report = progress or (lambda stage_name, fraction: None)
    y = block_resize(np.asarray(measurement, dtype=np.float64), setup.wall.shape)
    origin = np.asarray(start, dtype=np.float64)
    # Nelder-Mead ends after about 70 evaluations on full-size captures
    best, trace = _evidence_simplex(
        setup,
        y,
        origin,
        schedule,
        lambda n: report("evidence", 0.6 * min(n / 80.0, 1.0)),
        follows=schedule.evidence_grid_follows,
    )
    trace["refined"] = None
    period = float(lattice_step(setup, origin)[0])
    # the first pass's move along x in periods of its ripple (one patch's shadow)
    trace["moved_periods"] = abs(best[0] - origin[0]) / period

    def too_far(p: NDArray) -> bool:
        return float(np.linalg.norm(p - origin)) > schedule.evidence_max_move * period

    rows, cols = setup.scene.shape
    factor = schedule.evidence_refine_columns
    poor_fit = max(trace["misfit"]) > schedule.evidence_refine_misfit
    far_move = trace["moved_periods"] > schedule.evidence_refine_move
    # ray-cast meshes: their point-sampled visibility leaves a misfit of its own
    plate = setup.occluder.is_flat_plate
    if plate and factor > 1 and (poor_fit or far_move) and not too_far(best):
        finer = setup.with_scene_shape((rows, cols * factor))
        # from the first pass's end and from stage 3's estimate, the more likely
        # end kept: on the finer grid's own lattice ripple (one period 2.6 mm
        # for nature2019) the first pass's end can lie one period off
        best, trace["refined"] = _evidence_simplex(
            finer,
            y,
            [best, origin],
            schedule,
            lambda n: report("evidence", 0.6 + 0.39 * min(n / 80.0, 1.0)),
            follows=schedule.evidence_refine_follows,
            blas_threads=schedule.evidence_refine_blas_threads,
        )
    # a run-away end (unmodelled detail): stage 3's estimate stands
    trace["kept_start"] = too_far(best)
    if trace["kept_start"]:
        best = origin.copy()
    report("evidence", 1.0)
    evaluations = len(trace["path"]) + (len(trace["refined"]["path"]) if trace["refined"] else 0)
    return best, trace, evaluations


def _evidence_simplex(
    setup: Setup,
    y: NDArray,
    starts: NDArray | Sequence[NDArray],
    schedule: SearchSchedule,
    on_evaluation: Callable[[int], None],
    *,
    follows: bool,
    blas_threads: int = 1,
) -> tuple[NDArray, dict]:
    """Nelder–Mead runs of :func:`polish_by_evidence` on ``setup``'s grids.

    One run from each of ``starts`` (one point (3,) or several), all under
    the α calibrated at the first, and the most likely end is kept. The
    scene grid is the setup's or, with ``follows``, carried along with the
    occluder from the first start (:func:`follow_occluder`). Returns that
    end and the trace: the winning run's start and end, −2 log p at both,
    α, every evaluation's point and value (``path``, all runs), the scene
    grid, whether it followed and the misfit (χ²/ν per channel,
    :meth:`SceneEvidence.misfit`) at the end.
    """
    evidence = SceneEvidence(y, setup.scene.shape, smoothness=schedule.evidence_smoothness)
    path: list[tuple[list[float], float]] = []
    pinned = TransportModel(setup)
    points = np.atleast_2d(np.asarray(starts, dtype=np.float64))
    candidates = [
        q for k, q in enumerate(points) if not any(np.array_equal(q, r) for r in points[:k])
    ]
    reference = candidates[0]

    def transport(p: NDArray) -> NDArray:
        if not follows:
            return pinned.matrix(_tuple3(p))
        return TransportModel(follow_occluder(setup, p, reference)).matrix(_tuple3(p))

    with threadpool_limits(limits=blas_threads, user_api="blas"):
        evidence.calibrate(pinned.matrix(_tuple3(reference)))
        runs = [
            _simplex_run(evidence, transport, setup, origin, schedule, path, on_evaluation)
            for origin in candidates
        ]
        last, origin, best, first = min(runs, key=lambda run: run[0])
        misfit = evidence.misfit(transport(best)).tolist()
    assert evidence.alpha is not None
    trace = {
        "start": origin.tolist(),
        "end": best.tolist(),
        "start_value": first,
        "end_value": last,
        "starts": [q.tolist() for q in candidates],
        "alpha": evidence.alpha.tolist(),
        "path": path,
        "scene_shape": list(setup.scene.shape),
        "follows": follows,
        "misfit": misfit,
    }
    return best, trace


def _simplex_run(
    evidence: SceneEvidence,
    transport: Callable[[NDArray], NDArray],
    setup: Setup,
    origin: NDArray,
    schedule: SearchSchedule,
    path: list[tuple[list[float], float]],
    on_evaluation: Callable[[int], None],
) -> tuple[float, NDArray, NDArray, float]:
    """One Nelder–Mead run of :func:`_evidence_simplex` from ``origin``.

    Appends each evaluation to ``path``; returns (−2 log p at the end, the
    start, the end, −2 log p at the start). The start is the first vertex,
    so the end is never less likely than it.
    """
    scale = np.asarray(schedule.evidence_simplex, dtype=np.float64)
    first_index = len(path)

    def value(u: NDArray) -> float:
        p = origin + u * scale
        v = evidence.value(transport(p)) if _valid(setup, p) else float("inf")
        path.append((p.tolist(), v if np.isfinite(v) else float("nan")))
        on_evaluation(len(path))
        return v

    result = scipy.optimize.minimize(
        value,
        np.zeros(3),
        method="Nelder-Mead",
        options={
            "initial_simplex": np.vstack([np.zeros(3), np.eye(3)]),
            "xatol": schedule.evidence_tolerance / float(scale.min()),
            "fatol": 0.5,
            "maxfev": schedule.evidence_max_evaluations,
        },
    )
    end = origin + np.asarray(result.x) * scale
    first, last = path[first_index][1], float(result.fun)
    if not np.isfinite(last) or last > first:
        end, last = origin, first
    return (last if np.isfinite(last) else np.inf, origin, end, first)


def follow_occluder(
    setup: Setup, position: NDArray | Sequence[float], reference: NDArray | Sequence[float]
) -> Setup:
    """The setup with its scene grid carried along with the occluder.

    A ray from the wall point w through the occluder point o meets the
    scene plane at s = w(1 − κ) + κ o, κ = D/(D − y) (D the wall's distance,
    y the occluder's depth; the plate lies in one plane y). The grid line at
    g for the occluder at the reference o_r, y_r therefore casts the same
    shadow on the wall as the line at

    .. math::

        g' = (g - \\kappa_r o_r) \\frac{1 - \\kappa}{1 - \\kappa_r} + \\kappa o

    for the occluder at o, y (per axis, x and z; metres). For a move in x
    and z the plate then hides the same part of every (wall pixel, patch)
    pair as at the reference (a plate parallel to the wall; to first order
    for a mesh, κ taken at its anchor); a move in depth keeps the grid
    lines' shadows through the anchor and changes the shadow's size, which
    is what depth is measured by. A criterion evaluated on the moved grid
    no longer ripples with the lattice of the fixed one
    (:func:`lattice_step`: one period per patch the shadows cross), that
    is with how well the scene's own edges happen to line up with the
    patches, which says nothing about where the occluder is.
    """
    d = setup.wall.distance
    p, r = np.asarray(position, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    k, k_ref = d / (d - p[1]), d / (d - r[1])
    stretch = (1.0 - k) / (1.0 - k_ref)

    def moved(edges: tuple[float, float], o: float, o_ref: float) -> tuple[float, float]:
        lo, hi = ((g - k_ref * o_ref) * stretch + k * o for g in edges)
        return (float(lo), float(hi))

    scene = dataclasses.replace(
        setup.scene,
        x_range=moved(setup.scene.x_range, p[0], r[0]),
        z_range=moved(setup.scene.z_range, p[2], r[2]),
    )
    return dataclasses.replace(setup, scene=scene)


def lattice_step(setup: Setup, position: NDArray | Sequence[float]) -> NDArray[np.float64]:
    """Occluder moves (Δx, Δz) in metres that shift its shadow pattern by one scene patch.

    A ray from the wall point w through the occluder point o meets the
    scene plane at w + (o − w)·D/(D − y), so moving the occluder by δ
    moves every ray's scene end by δ·D/(D − y); one patch (width w_p,
    height h_p) is therefore δ = (w_p, h_p)·(D − y)/D, y the anchor's depth.
    """
    shrink = (setup.wall.distance - float(position[1])) / setup.wall.distance
    return np.array([setup.scene.patch_width, setup.scene.patch_height]) * shrink


def hop_patch_lattice(
    converged: _TVFitCriterion,
    search: _TVFitCriterion,
    setup: Setup,
    position: NDArray,
    rounds: Sequence[tuple[tuple[float, float, float], int, str]],
    *,
    ray_centre: NDArray | None = None,
) -> tuple[NDArray, dict]:
    """Move to the neighbouring patch row in z where converged F is lower (``tv_lattice_hop``).

    F (``converged``: fits from a cold start, iterated to convergence) is
    evaluated at p and at p ± Δz e_z, Δz from :func:`lattice_step`. Where a
    neighbour is lower, ``rounds`` of ``search`` (the final rounds'
    warm-started criterion) refine from it and the refined point replaces
    p if its converged F is below F(p). Returns the position and a trace
    entry (axis ``"lattice"``: the point checked, the z values tried, F at
    each, and the refined point's F and position when a hop was tried).
    """

    def cold(q: NDArray) -> tuple[float, NDArray | None]:
        """Converged F at q and the images fitted there."""
        converged.warm = None
        return float(converged.values(q[None])[0]), converged.warm

    p = np.asarray(position, dtype=np.float64)
    f0, _ = cold(p)
    dz = lattice_step(setup, p)[1]
    cands = [p - np.array([0.0, 0.0, dz]), p + np.array([0.0, 0.0, dz])]
    values, images = zip(*(cold(q) for q in cands), strict=True)
    entry: dict = {
        "axis": "lattice",
        "position": p.tolist(),
        "values": [float(p[2]), float(cands[0][2]), float(cands[1][2])],
        "residual": [v if np.isfinite(v) else float("nan") for v in (f0, *values)],
        "wall": list(setup.wall.shape),
    }
    i = int(np.argmin(values))
    if not values[i] < f0:
        return p, entry
    search.warm = images[i]  # start the refinement from the neighbour's converged images
    moved, _, _ = _coordinate_search(
        search, setup, cands[i], rounds, "tv", None, ray_centre=ray_centre
    )
    f1, _ = cold(moved)
    entry.update(hop_position=moved.tolist(), hop_residual=f1)
    return (moved if f1 < f0 else p), entry


def depth_trend(depths: NDArray, stein: NDArray) -> float:
    """Slope (per metre of depth) of the least-squares line through the Stein terms.

    The Monte-Carlo terms of a few noise probes scatter by about 5 % from
    position to position, while the trend they share (more degrees of
    freedom nearer the wall) is smooth over the few centimetres of the
    valley's floor; the line keeps the trend and averages the scatter.
    Zero unless at least three finite terms at distinct depths.
    """
    ok = np.isfinite(stein) & np.isfinite(depths)
    y, s = np.asarray(depths)[ok], np.asarray(stein)[ok]
    if np.unique(np.round(y, 6)).size < 3:
        return 0.0
    return float(np.polyfit(y, s, 1)[0])


def _coordinate_search(
    crit: _Criterion,
    setup: Setup,
    start: NDArray | Sequence[float],
    rounds: Sequence[tuple[tuple[float, float, float], int, str]],
    stage: str,
    progress: ProgressFn | None,
    *,
    ray_centre: NDArray | None = None,
) -> tuple[NDArray, list[dict], int]:
    """Line minima along the axes of each round in turn; with ``ray_centre`` the
    depth moves follow the ray from it through the current point (:func:`along_ray`)."""
    box = (setup.search.x, setup.search.y, setup.search.z)
    current = np.asarray(start, dtype=np.float64).copy()
    trace = []
    total = sum(len(order) for _, _, order in rounds)
    step = 0
    for r, (spans, points, order) in enumerate(rounds):
        for axis_name in order:
            axis = AXES[axis_name]
            value, cands, vals = _line_minimum(
                crit, current, axis, spans[axis], points, box, ray_centre=ray_centre
            )
            current = _moved(current, axis, value, ray_centre)
            trace.append(
                {
                    "round": r,
                    "axis": axis_name,
                    "values": cands[:, axis].tolist(),
                    "residual": np.where(np.isfinite(vals), vals, np.nan).tolist(),
                }
            )
            step += 1
            if progress is not None:
                progress(stage, step / total)
    return current, trace, crit.evaluations


def _line_minimum(
    crit: _Criterion,
    centre: NDArray,
    axis: int,
    span: float,
    points: int,
    box,
    *,
    max_shifts: int = 4,
    ray_centre: NDArray | None = None,
) -> tuple[float, NDArray, NDArray]:
    """Minimize R along one axis: a window of ``points`` over ± ``span``, moved while
    the lowest value sits on its edge (at most ``max_shifts`` times, never out of
    ``box``), then a parabolic step. Returns the value and all candidates and residuals.
    """
    lo, hi = box[axis]
    cands = _axis_candidates(
        np.asarray(centre, dtype=np.float64), axis, span, points, box, ray_centre
    )
    vals = crit.values(cands)
    for _ in range(max_shifts):
        if not np.isfinite(vals).any():
            break
        i = int(np.nanargmin(np.where(np.isfinite(vals), vals, np.nan)))
        edge = cands[i, axis]
        at_edge = (i == 0 and edge > lo + 1e-12) or (i == len(cands) - 1 and edge < hi - 1e-12)
        if not at_edge:
            break
        p = _moved(cands[i], axis, edge + (span if i else -span), ray_centre)
        more = _axis_candidates(p, axis, span, points, box, ray_centre)
        new = ~np.isin(more[:, axis], cands[:, axis])
        cands = np.concatenate([cands, more[new]])
        vals = np.concatenate([vals, crit.values(more[new])])
        order = np.argsort(cands[:, axis])
        cands, vals = cands[order], vals[order]
    if not np.isfinite(vals).any():
        return float(centre[axis]), cands, vals
    return _parabolic_minimum(cands[:, axis], vals), cands, vals


def _parabolic_minimum(x: NDArray, f: NDArray) -> float:
    """Minimizer of a parabola through the best sample and its neighbours."""
    i = int(np.nanargmin(np.where(np.isfinite(f), f, np.nan)))
    if i == 0 or i == len(x) - 1 or not np.isfinite(f[i - 1]) or not np.isfinite(f[i + 1]):
        return float(x[i])
    x0, x1, x2 = x[i - 1], x[i], x[i + 1]
    f0, f1, f2 = f[i - 1], f[i], f[i + 1]
    denom = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (f1 - f0) + x1 * (f0 - f2) + x0 * (f2 - f1)) / denom
    b = (x2**2 * (f0 - f1) + x1**2 * (f2 - f0) + x0**2 * (f1 - f2)) / denom
    if a <= 0:
        return float(x1)
    return float(np.clip(-b / (2 * a), x0, x2))
