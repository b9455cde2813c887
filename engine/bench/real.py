"""``periscope bench real``: the whole job on real captures, against what is known of them.

A capture folder holds the photo (any format ``periscope run`` accepts), its
setup (``setup.toml``, with the meshes it names), optionally the displayed
image (``truth.npy``, float (rows, cols, 3) in [0, 1], the project's scene
convention) and ``manifest.toml``:

.. code-block:: toml

    capture = "capture.npy"     # default: the one file named capture.*
    setup = "setup.toml"        # default
    truth = "truth.npy"         # default, when present
    [occluder]
    position = [0.55, 0.56, 0.08]   # the anchor as measured, metres
    uncertainty = 0.04              # of that measurement, metres

For each folder the benchmark runs the job (or, with ``known_position``,
the reconstruction alone at the manifest's position) and reports:

- the estimate's error against the manifest's position, with the
  manifest's uncertainty beside it, and the estimate's own σ per axis,
  whether it is trusted and, where there is no σ or no trust, why
  (:mod:`~periscope.engine.localize.uncertainty`);
- the reconstruction's Pearson correlation with the displayed image over
  all pixels and channels together, and per channel, and its PSNR after one
  least-squares gain for all channels (colour ratios kept; clipped to
  [0, 1]);
- λ per channel, the relative residual of the differenced data and
  χ²/ν per channel: ‖P D_v (y_c − A f̂_c)‖² / (2 σ̂_c² ν), σ̂_c the pixel
  noise estimated from the capture's high-frequency content
  (:func:`~periscope.engine.inverse.noise.estimate_noise_sigma`), 2σ̂² the
  variance of a vertical difference of two pixels and ν = M_d − N − 3 (M_d
  differenced rows, N scene unknowns, 3 for the room-light plane). On data
  the model explains χ²/ν ≈ 1; far above 1, the misfit is model error.
- the held-out χ²/ν and the model error's variance τ̂² per channel, with
  its standard error, from the automatic λ's blocked cross-validation
  (:class:`~periscope.engine.inverse.cross_validation.ModelError`): the
  misfit on bands of wall columns that the fit to the rest cannot predict.
- the seconds of each stage.
"""

from __future__ import annotations

import math
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.arrays import resize_area
from periscope.engine.bench.pipeline import fitted_falloff
from periscope.engine.bench.transport import peak_rss_bytes
from periscope.engine.capture.ingest import load_capture
from periscope.engine.capture.npy import read_npy_checked
from periscope.engine.errors import InputError
from periscope.engine.inverse.noise import estimate_noise_sigma
from periscope.engine.inverse.normal import background_model
from periscope.engine.model.setup import Setup, load_setup
from periscope.engine.pipeline import JobOptions, run_job

Vec3 = tuple[float, float, float]
ProgressFn = Callable[[str, float], None]


@dataclass(frozen=True)
class CaptureFolder:
    """What a capture folder holds (:func:`read_capture_folder`)."""

    name: str
    directory: Path
    capture: Path
    setup: Path
    truth: Path | None
    position: Vec3 | None
    uncertainty_m: float | None
    notes: dict[str, Any] = field(default_factory=dict)


@dataclass
class RealCase:
    """One real capture's figures (see the module docstring); lengths in cm unless named."""

    name: str
    directory: str
    known_position: bool
    position: Vec3
    reference_position: Vec3 | None
    uncertainty_cm: float | None
    error_cm: float | None
    error_axes_cm: Vec3 | None
    correlation: float | None
    correlation_channels: list[float] | None
    psnr_db: float | None
    lambdas: list[float]
    relative_residual: list[float]
    chi2_nu: list[float]
    noise_sigma: list[float]
    timings: dict[str, float]
    published_correlation: float | None = None
    heldout_chi2: list[float] | None = None
    sigma_cm: Vec3 | None = None
    trusted: bool | None = None
    uncertainty_reason: str | None = None
    model_error_variance: list[float] | None = None
    model_error_variance_error: list[float] | None = None
    fitted_falloff: dict[str, float] = field(default_factory=dict)


@dataclass
class RealBench:
    """All folders' cases (``to_dict`` is the ``--json`` output)."""

    known_position: bool
    cases: list[RealCase] = field(default_factory=list)
    peak_rss_bytes: int = 0
    total_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["benchmark"] = "real"
        return out


def _one_named(directory: Path, stem: str) -> Path | None:
    found = sorted(p for p in directory.glob(f"{stem}.*") if p.is_file())
    if len(found) > 1:
        names = ", ".join(p.name for p in found)
        raise InputError(f"{directory}: several {stem}.* files ({names}); name one in manifest")
    return found[0] if found else None


def read_capture_folder(directory: str | Path) -> CaptureFolder:
    """Read a capture folder's manifest (optional) and find its files.

    Raises
    ------
    InputError
        One line naming the folder and what is missing or malformed.
    """
    d = Path(directory)
    if not d.is_dir():
        raise InputError(f"{d}: not a folder")
    manifest: dict[str, Any] = {}
    if (d / "manifest.toml").is_file():
        try:
            manifest = tomllib.loads((d / "manifest.toml").read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as exc:
            raise InputError(f"{d / 'manifest.toml'}: invalid TOML ({exc})") from None
    capture = d / manifest["capture"] if "capture" in manifest else _one_named(d, "capture")
    if capture is None or not capture.is_file():
        raise InputError(f"{d}: no capture file (capture.* or manifest's capture)")
    setup = d / str(manifest.get("setup", "setup.toml"))
    if not setup.is_file():
        raise InputError(f"{d}: no setup file ({setup.name})")
    truth: Path | None = d / str(manifest.get("truth", "truth.npy"))
    if truth is not None and not truth.is_file():
        if "truth" in manifest:
            raise InputError(f"{d}: the manifest's truth file {truth.name} is missing")
        truth = None
    occ = manifest.get("occluder", {})
    position = occ.get("position")
    if position is not None:
        try:
            position = tuple(float(v) for v in position)
        except (TypeError, ValueError):
            position = ()
        if len(position) != 3 or not all(math.isfinite(v) for v in position):
            raise InputError(f"{d}: manifest [occluder] position must be three numbers (m)")
    uncertainty = occ.get("uncertainty")
    if uncertainty is not None and not (isinstance(uncertainty, int | float) and uncertainty >= 0):
        raise InputError(f"{d}: manifest [occluder] uncertainty must be a length >= 0 (m)")
    return CaptureFolder(
        name=str(manifest.get("name", d.name)),
        directory=d,
        capture=capture,
        setup=setup,
        truth=truth,
        position=position,
        uncertainty_m=None if uncertainty is None else float(uncertainty),
        notes={k: v for k, v in manifest.items() if k == "reference"},
    )


def _load_truth(path: Path, shape: tuple[int, int]) -> NDArray[np.float64]:
    truth = np.asarray(read_npy_checked(path), dtype=np.float64)
    if truth.ndim != 3 or truth.shape[2] != 3 or not np.all(np.isfinite(truth)):
        raise InputError(f"{path}: expected a finite (rows, cols, 3) image, got {truth.shape}")
    if truth.shape[:2] != shape:
        truth = resize_area(truth, shape)
    return truth


def compare_with_truth(image: NDArray, truth: NDArray) -> tuple[float, list[float], float]:
    """Correlation (all channels together, and per channel) and PSNR after one gain.

    The PSNR scales the reconstruction by g = ⟨f, t⟩ / ⟨f, f⟩ (one gain for
    all channels), clips to [0, 1] and compares with the truth t ∈ [0, 1].
    """
    f = np.asarray(image, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)

    def corr(a: NDArray, b: NDArray) -> float:
        a, b = a.ravel() - a.mean(), b.ravel() - b.mean()
        den = float(np.sqrt((a @ a) * (b @ b)))
        return float(a @ b) / den if den > 0 else float("nan")

    per = [corr(f[:, :, c], t[:, :, c]) for c in range(3)]
    gain = float((f * t).sum() / max((f * f).sum(), 1e-300))
    mse = float(np.mean((np.clip(gain * f, 0.0, 1.0) - t) ** 2))
    psnr = 10.0 * math.log10(1.0 / mse) if mse > 0 else float("inf")
    return corr(f, t), per, psnr


def misfit_per_channel(
    y: NDArray, fit: NDArray, scene_size: int
) -> tuple[list[float], list[float], list[float]]:
    """Relative residual, χ²/ν and σ̂ per channel of the differenced data (module docstring)."""
    rows, cols, nch = y.shape
    d = background_model(y.reshape(-1, nch), (rows, cols), difference=True)
    r = background_model((y - fit).reshape(-1, nch), (rows, cols), difference=True)
    sigma = estimate_noise_sigma(y)
    nu = max(d.shape[0] - scene_size - 3, 1)
    rr, dd = (r**2).sum(axis=0), (d**2).sum(axis=0)
    rel = [float(np.sqrt(rr[c] / max(dd[c], 1e-300))) for c in range(nch)]
    chi2 = [
        float(rr[c] / (2.0 * sigma[c] ** 2 * nu)) if sigma[c] > 0 else float("inf")
        for c in range(nch)
    ]
    return rel, chi2, [float(s) for s in sigma]


def prepare_folders(
    directories: Sequence[str | Path], *, known_position: bool = False
) -> list[tuple[CaptureFolder, Setup]]:
    """Every folder read and its setup loaded, before any job runs (errors name the folder)."""
    if not directories:
        raise InputError("no capture folder given")
    prepared = []
    for d in directories:
        f = read_capture_folder(d)
        if known_position and f.position is None:
            raise InputError(f"{f.directory}: --known-position needs [occluder] position")
        prepared.append((f, load_setup(f.setup)))
    return prepared


def bench_real(
    directories: Sequence[str | Path] | Sequence[tuple[CaptureFolder, Setup]],
    *,
    known_position: bool = False,
    progress: ProgressFn | None = None,
    on_case: Callable[[RealCase], None] | None = None,
) -> RealBench:
    """Run the job on each capture folder (see the module docstring).

    Parameters
    ----------
    directories : sequence of paths, or of (CaptureFolder, Setup)
        Capture folders, each checked before any job runs; or what
        :func:`prepare_folders` made of them (not read again).
    known_position : bool
        Reconstruct at the manifest's position instead of localizing (the
        manifest must give one).
    progress : callable, optional
        ``progress(label, fraction)`` over all folders.
    on_case : callable, optional
        Called with each finished case.
    """
    t0 = time.perf_counter()
    if directories and all(isinstance(d, tuple) for d in directories):
        prepared = [d for d in directories if isinstance(d, tuple)]
    else:
        paths = [d for d in directories if not isinstance(d, tuple)]
        prepared = prepare_folders(paths, known_position=known_position)
    report = progress or (lambda label, fraction: None)
    bench = RealBench(known_position=known_position)
    for i, (f, setup) in enumerate(prepared):
        t = time.perf_counter()
        measurement = load_capture(f.capture, setup)
        load_s = time.perf_counter() - t
        options = JobOptions(
            localize=not known_position, occluder=f.position if known_position else None
        )

        def stage(name: str, fraction: float, i: int = i, label: str = f.name) -> None:
            report(f"{label} {name}", (i + min(max(fraction, 0.0), 1.0)) / len(prepared))

        result = run_job(setup, measurement, options, progress=stage)
        rec = result.reconstruction
        rel, chi2, sigma = misfit_per_channel(measurement.data, result.model_fit, setup.scene.size)
        correlation = per_channel = psnr = None
        if f.truth is not None:
            truth = _load_truth(f.truth, setup.scene.shape)
            correlation, per_channel, psnr = compare_with_truth(rec.image, truth)
        error = axes = None
        if f.position is not None:
            delta = np.subtract(result.position, f.position) * 100.0
            error, axes = (
                float(np.linalg.norm(delta)),
                (float(delta[0]), float(delta[1]), float(delta[2])),
            )
        ref = f.notes.get("reference", {})
        model_error = rec.diagnostics.get("model_error") or {}
        uncertainty = result.estimate.uncertainty if result.estimate is not None else None
        sigma_m = None if uncertainty is None else uncertainty.sigma
        sigma_cm = (
            None
            if sigma_m is None
            else (float(100 * sigma_m[0]), float(100 * sigma_m[1]), float(100 * sigma_m[2]))
        )
        case = RealCase(
            name=f.name,
            directory=str(f.directory),
            known_position=known_position,
            position=result.position,
            reference_position=f.position,
            uncertainty_cm=None if f.uncertainty_m is None else 100.0 * f.uncertainty_m,
            error_cm=error,
            error_axes_cm=axes,
            correlation=correlation,
            correlation_channels=per_channel,
            psnr_db=psnr,
            lambdas=[float(v) for v in rec.lam],
            relative_residual=rel,
            chi2_nu=chi2,
            noise_sigma=sigma,
            timings={"load": load_s, **result.timings},
            published_correlation=ref.get("published_correlation"),
            heldout_chi2=model_error.get("heldout_chi2"),
            sigma_cm=sigma_cm,
            trusted=None if uncertainty is None else uncertainty.trusted,
            uncertainty_reason=None if uncertainty is None else uncertainty.reason,
            model_error_variance=model_error.get("variance"),
            model_error_variance_error=model_error.get("variance_error"),
            fitted_falloff=fitted_falloff(rec.diagnostics.get("calibration")),
        )
        bench.cases.append(case)
        if on_case is not None:
            on_case(case)
    report("done", 1.0)
    bench.peak_rss_bytes = peak_rss_bytes()
    bench.total_s = time.perf_counter() - t0
    return bench
