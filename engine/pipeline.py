"""One job, end to end: measurement + setup → occluder estimate → hidden scene.

:func:`run_job` is the single way a job runs; the command line, the
service's workers and the cluster backend call it (the cluster runs its two
parts, :func:`locate` and :func:`complete_job`, as separate tasks). It does no file I/O: the
caller ingests the capture (:mod:`periscope.engine.capture.ingest`) and writes the
result (:mod:`periscope.engine.report`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from periscope.engine.calibrate.falloff import calibrate_falloff
from periscope.engine.capture.measurement import Measurement
from periscope.engine.errors import InputError
from periscope.engine.inverse.difference_scale import difference_scale, reconstruction_system
from periscope.engine.inverse.ensemble import Mapper, reconstruct_ensemble
from periscope.engine.inverse.reconstruct import (
    Reconstruction,
    channel_lambdas,
    reconstruct_scene,
)
from periscope.engine.localize import OccluderEstimate, SearchSchedule, localize_occluder
from periscope.engine.localize.margin import choose_margin, crop_to_window, modelled_setup
from periscope.engine.model.setup import Setup, check_occluder_position
from periscope.engine.model.transport import TransportModel

ProgressFn = Callable[[str, float], None]


@dataclass(frozen=True)
class JobOptions:
    """What to do with a capture.

    Attributes
    ----------
    localize : bool
        Estimate the occluder position (else use ``occluder``, or the setup's).
    occluder : (x, y, z) or None
        A known anchor position, metres.
    ensemble : bool
        Use the 49-position ensemble (equation 8).
    lam : float or None
        λ for every channel; automatic when None.
    schedule : SearchSchedule
        The localization search.
    difference_scale : float or None
        σ (wall rows) of the reconstruction's vertical difference; from the
        setup's geometry when None
        (:func:`~periscope.engine.inverse.difference_scale.difference_scale`),
        0 for the plain difference of neighbouring rows.
    """

    localize: bool = True
    occluder: tuple[float, float, float] | None = None
    ensemble: bool = False
    lam: float | None = None
    schedule: SearchSchedule = field(default_factory=SearchSchedule)
    difference_scale: float | None = None


@dataclass(frozen=True)
class JobResult:
    """Everything a job produced (see :mod:`periscope.engine.report`)."""

    setup: Setup
    measurement: Measurement
    position: tuple[float, float, float]
    estimate: OccluderEstimate | None
    reconstruction: Reconstruction
    model_fit: NDArray[np.float64]
    timings: dict[str, float]


def model_fit(a: NDArray, image: NDArray, y: NDArray) -> NDArray[np.float64]:
    """Â f̂ plus the per-column offset the vertical difference cannot see."""
    rows, cols = y.shape[:2]
    fit = (a @ image.reshape(-1, 3)).reshape(rows, cols, 3)
    offset = (y - fit).mean(axis=0, keepdims=True)
    return fit + offset


@dataclass(frozen=True)
class Located:
    """Where the occluder is, as the first part of a job found it.

    Attributes
    ----------
    position : (x, y, z)
        The anchor position used for the reconstruction, metres.
    estimate : OccluderEstimate or None
        Localization's estimate (None when the position was given).
    seconds : float or None
        Localization's wall time (None when the position was given).
    """

    position: tuple[float, float, float]
    estimate: OccluderEstimate | None
    seconds: float | None


def locate(
    setup: Setup,
    measurement: Measurement,
    options: JobOptions | None = None,
    *,
    progress: ProgressFn | None = None,
) -> Located:
    """The first part of :func:`run_job`: the occluder's position (localized unless known).

    Parameters
    ----------
    setup : Setup
    measurement : Measurement
        At the setup's wall grid.
    options : JobOptions, optional
    progress : callable, optional
        ``progress(stage, fraction)``; stages "localize:…".
    """
    options = options or JobOptions()
    report = progress or (lambda stage, fraction: None)
    if measurement.shape != setup.wall.shape:
        raise InputError(
            f"measurement grid {measurement.shape} does not match the setup's {setup.wall.shape}"
        )
    estimate: OccluderEstimate | None = None
    seconds: float | None = None
    t0 = time.perf_counter()
    if options.occluder is not None:
        position = options.occluder
    elif options.localize:
        estimate = localize_occluder(
            modelled_setup(setup)[0],
            measurement.data,
            schedule=options.schedule,
            progress=lambda stage, f: report(f"localize:{stage}", f),
        )
        position = estimate.position
        seconds = time.perf_counter() - t0
    elif setup.occluder.position is not None:
        position = setup.occluder.position
    else:
        raise InputError("no occluder position: localize, or give one")
    check_occluder_position(setup, position)
    return Located((float(position[0]), float(position[1]), float(position[2])), estimate, seconds)


def run_job(
    setup: Setup,
    measurement: Measurement,
    options: JobOptions | None = None,
    *,
    progress: ProgressFn | None = None,
) -> JobResult:
    """Localize (unless the position is known) and reconstruct.

    Parameters
    ----------
    setup : Setup
    measurement : Measurement
        At the setup's wall grid.
    options : JobOptions, optional
    progress : callable, optional
        ``progress(stage, fraction)``; stages "localize", "reconstruct".
    """
    located = locate(setup, measurement, options, progress=progress)
    return complete_job(setup, measurement, located, options, progress=progress)


def complete_job(
    setup: Setup,
    measurement: Measurement,
    located: Located,
    options: JobOptions | None = None,
    *,
    progress: ProgressFn | None = None,
    mapper: Mapper | None = None,
) -> JobResult:
    """The second part of :func:`run_job`: the reconstruction at ``located.position``.

    Parameters
    ----------
    setup : Setup
    measurement : Measurement
    located : Located
        From :func:`locate` (on this or another process).
    options : JobOptions, optional
    progress : callable, optional
        ``progress(stage, fraction)``; stage "reconstruct".
    mapper : callable, optional
        Computes the ensemble's members elsewhere (see
        :func:`~periscope.engine.inverse.ensemble.reconstruct_ensemble`).
    """
    options = options or JobOptions()
    report = progress or (lambda stage, fraction: None)
    position = located.position
    timings: dict[str, float] = {}
    if located.seconds is not None:
        timings["localize"] = located.seconds
    t0 = time.perf_counter()
    report("reconstruct", 0.0)
    # the window and, where the setup asks for one, its margin (cropped below)
    work, margin = modelled_setup(setup)
    calibration = None
    if work.emitter.fit_falloff:
        # fitted again at the position found, around the fit the localization ran
        # on; the reconstruction runs on this fit
        earlier = located.estimate.calibration if located.estimate is not None else None
        calibration = calibrate_falloff(
            work,
            measurement.data,
            position,
            lam=None if options.lam is None else channel_lambdas(options.lam),
            around=earlier,
            progress=lambda f: report("reconstruct", 0.6 * f),
        )
        work = calibration.setup
        timings["calibrate"] = time.perf_counter() - t0
    scale = (
        difference_scale(work, position)
        if options.difference_scale is None
        else float(options.difference_scale)
    )
    margin_choice = chosen = None
    if setup.scene.fit_margin:
        t1 = time.perf_counter()
        margin_choice, chosen = choose_margin(
            setup,
            measurement.data,
            position,
            emitter=work.emitter,
            scale=scale,
            progress=lambda f: report("reconstruct", 0.9 * f),
        )
        work, margin = chosen.setup, chosen.margin
        timings["margin"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    a = TransportModel(work).matrix(position) if chosen is None else chosen.transport
    timings["transport"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    if chosen is not None and not options.ensemble and options.lam is None:
        rec = chosen.reconstruction
    elif options.ensemble:
        rec = reconstruct_ensemble(
            work,
            measurement.data,
            position,
            lam=options.lam,
            progress=lambda f: report("reconstruct", f),
            mapper=mapper,
            scale=scale,
        )
    else:
        system = reconstruction_system(a, work, position, scale=scale)
        rec = reconstruct_scene(
            system, measurement.data, scene_shape=work.scene.shape, lam=options.lam
        )
    if measurement.channel_gains is not None:
        gains = np.asarray(measurement.channel_gains, dtype=np.float64)
        rec = Reconstruction(rec.image * gains, rec.lam, rec.diagnostics)
    timings["reconstruct"] = time.perf_counter() - t2
    report("reconstruct", 1.0)
    fit = model_fit(
        a,
        rec.image
        if measurement.channel_gains is None
        else rec.image / np.asarray(measurement.channel_gains),
        measurement.data,
    )
    rec = Reconstruction(
        np.ascontiguousarray(crop_to_window(rec.image, margin)),
        rec.lam,
        {
            **rec.diagnostics,
            "scene_margin": margin.to_dict(),
            "margin_choice": None if margin_choice is None else margin_choice.to_dict(),
            "difference_scale": scale,
            "calibration": None if calibration is None else calibration.to_dict(),
        },
    )
    timings["total"] = time.perf_counter() - t0 + (located.seconds or 0.0)
    return JobResult(
        setup=setup,
        measurement=measurement,
        position=position,
        estimate=located.estimate,
        reconstruction=rec,
        model_fit=fit,
        timings=timings,
    )
