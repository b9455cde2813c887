"""A job's outputs as files: ``result.json``, ``scene.npy``, ``scene.png``, ``report.png``.

``result.json`` holds at least ``occluder_position`` [x, y, z] (m),
``occluder_position_per_channel``, ``lambda`` per channel, ``timings`` per
stage (s), ``version``, ``setup`` and ``capture`` (what ingestion found:
format, camera make and model, black and white levels, exposure times and
ISO, the saturated fraction per channel with warnings above 0.1 %, the wall
region used, the burst's frames used and rejected), ``uncertainty`` (the
position's covariance, σ and the scene patch's shadow per axis, whether the
estimate is trusted: :meth:`PositionUncertainty.to_dict`) and ``warnings``
(the capture's and the position's, one line each); ``scene.npy`` is float32 (rows, cols, 3),
linear and non-negative; ``scene.png`` is the 8-bit display image;
``report.png`` shows measurement, model fit, residual, score landscape and
reconstruction side by side.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from periscope.engine.capture.measurement import Measurement
from periscope.engine.inverse.reconstruct import to_display
from periscope.engine.localize.uncertainty import PositionUncertainty, unknown_uncertainty
from periscope.engine.pipeline import JobResult

from periscope import __version__


def psnr(image: NDArray, truth: NDArray) -> float:
    """PSNR (dB) of ``image`` against ``truth``, both scaled by the truth's peak.

    The reconstruction is first fitted to the truth by one least-squares gain
    (the overall brightness of a hidden scene is not identifiable from a
    relative measurement).
    """
    t = np.asarray(truth, dtype=np.float64)
    x = np.asarray(image, dtype=np.float64)
    gain = float((x * t).sum() / max((x * x).sum(), 1e-300))
    peak = float(t.max()) or 1.0
    mse = float(np.mean((gain * x / peak - t / peak) ** 2))
    return float(10 * np.log10(1.0 / max(mse, 1e-30)))


def ssim(image: NDArray, truth: NDArray) -> float:
    """Structural similarity (scikit-image, per channel averaged), same gain as :func:`psnr`.

    The window is 7 × 7, or the largest odd size that fits a smaller image
    (NaN below 3 × 3).
    """
    from skimage.metrics import structural_similarity

    t = np.asarray(truth, dtype=np.float64)
    x = np.asarray(image, dtype=np.float64)
    gain = float((x * t).sum() / max((x * x).sum(), 1e-300))
    peak = float(t.max()) or 1.0
    side = min(t.shape[0], t.shape[1])
    win = min(7, side if side % 2 else side - 1)
    if win < 3:
        return float("nan")
    return float(
        structural_similarity(
            gain * x / peak, t / peak, channel_axis=2, data_range=1.0, win_size=win
        )
    )


def position_uncertainty(result: JobResult) -> PositionUncertainty:
    """The estimate's uncertainty, or an unknown one where the position was given."""
    est = result.estimate
    if est is not None and est.uncertainty is not None:
        return est.uncertainty
    reason = "the occluder position was given, not estimated"
    return unknown_uncertainty(result.setup, result.position, reason)


def result_summary(result: JobResult) -> dict[str, Any]:
    """The JSON-friendly content of ``result.json``."""
    est = result.estimate
    rec = result.reconstruction
    uncertainty = position_uncertainty(result)
    warning = uncertainty.warning()
    out: dict[str, Any] = {
        "version": __version__,
        "occluder_position": list(result.position),
        "occluder_position_per_channel": [list(p) for p in est.per_channel] if est else None,
        "occluder_position_subspace": list(est.subspace_position) if est else None,
        "occluder_localized": est is not None,
        "lambda": rec.lam,
        "timings": result.timings,
        "reconstruction": {
            "channels": [
                {k: v for k, v in ch.items() if k != "sweep"}
                for ch in rec.diagnostics.get("channels", [])
            ],
            "ensemble": rec.diagnostics.get("ensemble"),
            "model_error": rec.diagnostics.get("model_error"),
            "scene_margin": rec.diagnostics.get("scene_margin"),
            "difference_scale": rec.diagnostics.get("difference_scale"),
            "margin_choice": rec.diagnostics.get("margin_choice"),
            "calibration": rec.diagnostics.get("calibration"),
        },
        "measurement": {
            "sources": result.measurement.sources,
            "channel_gains": result.measurement.channel_gains,
        },
        "capture": result.measurement.metadata,
        "setup": result.setup.to_dict(),
        "uncertainty": uncertainty.to_dict(),
        "warnings": [
            *[str(w) for w in result.measurement.metadata.get("warnings", [])],
            *([warning] if warning else []),
        ],
    }
    if est is not None:
        out["localization"] = {"evaluations": est.evaluations, "landscape": est.landscape}
    truth = result.measurement.ground_truth
    if truth is not None and truth.shape == rec.image.shape:
        out["quality"] = {"psnr_db": psnr(rec.image, truth), "ssim": ssim(rec.image, truth)}
    return out


def write_result(result: JobResult, out_dir: Path) -> dict[str, Any]:
    """Write the job's files into ``out_dir`` (created); returns the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = result_summary(result)
    (out_dir / "result.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    np.save(out_dir / "scene.npy", result.reconstruction.image.astype(np.float32))
    save_png(out_dir / "scene.png", to_display(result.reconstruction.image))
    plot_report(result, out_dir / "report.png")
    return summary


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


def save_png(path: Path, image: NDArray[np.uint8]) -> None:
    """Write an 8-bit RGB image (rows, cols, 3) as PNG (Pillow)."""
    from PIL import Image

    Image.fromarray(image).save(path)


def _display_measurement(y: NDArray) -> NDArray:
    img = np.maximum(y, 0.0)
    return img / max(float(np.percentile(img, 99.5)), 1e-30)


def plot_report(result: JobResult, path: Path) -> None:
    """The report figure: measurement, fit, residual, landscape, reconstruction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    y = result.measurement.data
    fit = result.model_fit
    truth = result.measurement.ground_truth
    valley = result.estimate.landscape.get("valley") if result.estimate else None
    panels = 5 + (truth is not None) + bool(valley)
    fig, axes = plt.subplots(1, panels, figsize=(3.4 * panels, 3.6), constrained_layout=True)
    scale = max(float(np.percentile(y, 99.5)), 1e-30)
    axes[0].imshow(np.clip(y / scale, 0, 1))
    axes[0].set_title("measurement")
    axes[1].imshow(np.clip(fit / scale, 0, 1))
    axes[1].set_title("model fit")
    resid = (y - fit).mean(axis=2)
    lim = float(np.percentile(np.abs(resid), 99)) or 1.0
    im = axes[2].imshow(resid, cmap="RdBu_r", vmin=-lim, vmax=lim)
    rel = float(np.linalg.norm(y - fit)) / max(
        float(np.linalg.norm(y - y.mean(axis=(0, 1)))), 1e-30
    )
    title = f"residual ({100 * rel:.1f} % of contrast)"
    model_error = result.reconstruction.diagnostics.get("model_error")
    if model_error:
        chi2 = " / ".join(f"{v:.2f}" for v in model_error["heldout_chi2"])
        title += f"\nheld-out χ²/ν R/G/B {chi2}"
    for key, fit in (result.reconstruction.diagnostics.get("calibration") or {}).items():
        if fit.get("fitted"):
            axis = key.removeprefix("falloff_")
            title += f"\n{axis} fall-off {fit['exponent']:.1f} ± {fit['sigma']:.1f} (fitted)"
    axes[2].set_title(title, fontsize=9)
    fig.colorbar(im, ax=axes[2], shrink=0.7)
    _plot_landscape(axes[3], result)
    k = 4
    if valley:
        _plot_valley(axes[k], valley, result.position)
        k += 1
    axes[k].imshow(to_display(result.reconstruction.image))
    _title_position(axes[k], result)
    if truth is not None:
        axes[k + 1].imshow(to_display(truth))
        axes[k + 1].set_title("ground truth")
    for ax in (axes[0], axes[1], axes[2], *axes[k:]):
        ax.set_xticks([])
        ax.set_yticks([])
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _title_position(ax: Any, result: JobResult) -> None:
    """The reconstruction's title: the position, its σ and, if untrusted, why."""
    x, yy, z = result.position
    lines = ["reconstruction", f"occluder ({x:.3f}, {yy:.3f}, {z:.3f}) m"]
    uncertainty = position_uncertainty(result)
    sigma = uncertainty.sigma
    if sigma is not None:
        sx, sy, sz = 100.0 * sigma
        lines.append(f"σ ({sx:.2f}, {sy:.2f}, {sz:.2f}) cm")
    colour = "black"
    if uncertainty.trusted is False:
        sh = ", ".join(f"{100.0 * v:.2f}" for v in uncertainty.shadow)
        lines += ["NOT TRUSTED to a patch's shadow", f"({sh}) cm"]
        colour = "tab:red"
    ax.set_title("\n".join(lines), fontsize=9, color=colour)


def _plot_valley(ax: Any, valley: list[dict], position: tuple[float, float, float]) -> None:
    """The valley scan: lowest model residual over (x, z) at each depth."""
    depth = 100 * np.array([t["depth"] for t in valley])
    res = np.array([t["residual"] for t in valley], dtype=np.float64)
    ax.plot(depth, res, "o-", color="k", ms=3, lw=1)
    ax.axvline(100 * position[1], color="tab:red", lw=1, label="estimate")
    ax.set_xlabel("depth y, distance from the scene (cm)")
    ax.set_ylabel("relative residual")
    ax.set_title("valley scan: residual per depth", fontsize=9)
    ax.legend(fontsize=7)


def _plot_landscape(ax: Any, result: JobResult) -> None:
    est = result.estimate
    if est is None:
        ax.text(0.5, 0.5, "position given\n(no search)", ha="center", va="center")
        ax.set_axis_off()
        return
    colours = ["tab:red", "tab:green", "tab:blue"]
    rounds = est.landscape.get("rounds", [])
    last = max((r["round"] for r in rounds), default=0)
    for r in rounds:
        if r["round"] != last:
            continue
        vals = np.asarray(r["values"]) - est.position["xyz".index(r["axis"])]
        sc = np.asarray(r["scores"], dtype=np.float64)
        rng = np.nanmax(sc) - np.nanmin(sc)
        norm = (sc - np.nanmin(sc)) / (rng if rng > 0 else 1.0)
        style = {"x": "-", "y": ":", "z": "--"}[r["axis"]]
        ax.plot(100 * vals, norm, style, color=colours[r["channel"] % 3], lw=1)
    fits = est.landscape.get("polish", []) + est.landscape.get("tv", [])
    for trace in fits:
        # the first coordinate round of each model-fit stage (R, then the TV fit F)
        if trace["round"] != 0 or trace["axis"] not in ("x", "y", "z"):
            continue
        vals = np.asarray(trace["values"]) - est.position["xyz".index(trace["axis"])]
        res = np.asarray(trace["residual"], dtype=np.float64)
        rng = np.nanmax(res) - np.nanmin(res)
        norm = 1 - (res - np.nanmin(res)) / (rng if rng > 0 else 1.0)
        ax.plot(100 * vals, norm, "o-", color="k", ms=2, lw=0.8, label=f"fit {trace['axis']}")
    ax.set_xlabel("offset from estimate (cm)")
    ax.set_title("score per axis (x — , z --, y ··)\nblack: model fit (inverted)", fontsize=9)
    ax.set_ylim(-0.05, 1.05)


def write_measurement_png(measurement: Measurement, path: Path) -> None:
    """The measurement as an 8-bit image (the same display scaling as ``scene.png``)."""
    save_png(path, to_display(measurement.data))
