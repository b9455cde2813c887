"""The tables of ``periscope bench honest`` (:mod:`periscope.engine.bench.honest`)."""

from __future__ import annotations

from typing import Any

from periscope.engine.bench.table import Table


def _xyz(v: list[float], fmt: str = "+.2f") -> str:
    return " ".join(format(x, fmt) for x in v)


def _triple(vs: list[float], fmt: str) -> str:
    return "/".join(format(v, fmt) for v in vs)


def honest_tables(data: dict[str, Any]) -> list[Table]:
    """The accuracy table (one row per capture, the targets in its notes) and the seconds."""
    cases = data.get("cases", [])
    split = data.get("split", "?")
    margin = f"{data.get('scene_margin') or 0.0:g}"
    head = ["split", "geometry", "scene", "photons", "seed", "position m", "margin"]

    def key(c: dict) -> list[str]:
        return [
            c["split"],
            c["geometry"],
            c["scene"],
            f"{c['photons']:.0e}",
            f"{c['seed']}",
            _xyz(c["true_position"], ".3f"),
            margin,
        ]

    s = data.get("summary") or {}
    notes = []
    if s:
        worst = s.get("worst_error_cm_1e6", {})
        listed = "; ".join(f"{k}: {v:.2f} cm" for k, v in worst.items()) or "none at 1e6"
        notes += [
            f"{split} split, margin {margin}: errors at 1e6 within "
            f"{s['target_error_cm']:.0f} cm on every geometry and position: "
            f"{'yes' if s['errors_met_1e6'] else 'no'} "
            f"({s['within_1e6']} of {s['cases_1e6']} captures; largest per position: {listed})",
            f"{split} split, margin {margin}: image at the estimate within "
            f"{s['target_gap_db']} dB of the image at the true position on "
            f"{s['within_gap']} of {len(cases)} captures "
            f"({100 * s['fraction_within_gap']:.0f} %; target "
            f"{100 * s['target_fraction']:.0f} %: {'met' if s['gap_met'] else 'not met'})",
        ]
    notes.append(
        "captures: scene at 3 x 3 pixels per patch, random sub-patch offset (offset x z, "
        "patches), rendered 20 % beyond the window on each side; curved, coloured room "
        "light (room: what the cancellation leaves of it over the signal it keeps); RGGB "
        "sites, shot and read noise, 12- or 14-bit data, the pipeline's superpixel "
        "demosaicing; margin: the inversion's [scene] margin (0: the window alone); PSNR "
        "after one gain, against the truth inside the window on the patch grid; corr: "
        "Pearson correlation over all channels"
        + ("; --quick: small grids, not the figures" if data.get("quick") else "")
    )
    accuracy = Table(
        "honest simulated captures: localization (error = estimate - truth) and the image "
        "at the estimate and at the true position",
        [
            *head,
            "err cm",
            "dx dy dz cm",
            "PSNR est",
            "PSNR true",
            "diff dB",
            "corr est",
            "corr true",
            "lambda est R/G/B",
            "chi2/nu est R/G/B",
            "offset x z",
            "room",
        ],
        [
            [
                *key(c),
                f"{c['error_cm']:.2f}",
                _xyz(c["error_axes_cm"]),
                f"{c['psnr_est_db']:.2f}",
                f"{c['psnr_true_db']:.2f}",
                f"{c['psnr_diff_db']:+.2f}",
                f"{c['correlation_est']:.3f}",
                f"{c['correlation_true']:.3f}",
                _triple(c["lambda_est"], ".0e"),
                _triple(c["chi2_nu_est"], ".1f"),
                _xyz(c["offset_patches"], ".2f"),
                f"{c['room_residual']:.3f}",
            ]
            for c in cases
        ],
        "accuracy",
        notes,
    )
    seconds = Table(
        "honest simulated captures: seconds per stage",
        [*head, "render", "simulate", "localize", "transport", "reconstruct", "job", "true job"],
        [
            [
                *key(c),
                *(
                    f"{c['timings'].get(k, 0.0):.1f}"
                    for k in (
                        "render",
                        "simulate",
                        "localize",
                        "transport",
                        "reconstruct",
                        "total",
                        "true_job",
                    )
                ),
            ]
            for c in cases
        ],
        "performance",
        [
            f"render: this capture's share of its position's rendering (all its captures "
            f"at once; {data.get('render_s', 0):.0f} s in all); benchmark "
            f"{data.get('total_s', 0):.0f} s, peak memory "
            f"{data.get('peak_rss_bytes', 0) / 1024**2:.0f} MiB"
        ],
    )
    return [accuracy, seconds]


def describe_honest(data: dict[str, Any]) -> str:
    """What an honest run covered, for the list of runs."""
    cases = data.get("cases", [])
    geometries = ", ".join(dict.fromkeys(c["geometry"] for c in cases))
    scenes = ", ".join(dict.fromkeys(c["scene"] for c in cases))
    photons = ", ".join(f"{p:.0e}" for p in dict.fromkeys(c["photons"] for c in cases))
    quick = " (--quick)" if data.get("quick") else ""
    margin = data.get("scene_margin") or 0.0
    modelled = f"; the inversion's scene margin {margin:g}" if margin else ""
    return (
        f", {data.get('split')} split{quick}, {len(cases)} captures: {geometries}; "
        f"{scenes} at {photons} photo-electrons{modelled}"
    )
