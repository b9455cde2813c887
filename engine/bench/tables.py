"""The benchmarks' figures as tables: plain text for the terminal, Markdown for ``docs/``.

Every table is built from a benchmark's JSON dict (what ``--json`` writes),
never from live objects, so that ``periscope bench markdown RESULT.json``
re-makes exactly the tables a run printed. Each table is tagged with the
part of the documentation it belongs to: ``accuracy`` (errors, PSNR, λ) or
``performance`` (seconds, rays per second, memory).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence
from typing import Any

from periscope.engine.bench.honest_table import describe_honest, honest_tables
from periscope.engine.bench.meshes_table import mesh_tables
from periscope.engine.bench.table import TEXT_COLUMNS, Table
from periscope.engine.bench.throughput_table import throughput_tables

#: Seconds of the published MATLAB code for one job (18 min to localize,
#: 48 s to reconstruct; a constant from the paper, not run here).
PUBLISHED_JOB_S = 18 * 60 + 48

PARTS = ("accuracy", "performance")


def _mib(n: float) -> str:
    return f"{n / 1024**2:.0f}"


def _sigma_cell(sigma: list[float] | None, trusted: bool | None) -> str:
    """σ per axis (cm), marked where the estimate is not trusted."""
    if sigma is None:
        return "-"
    cell = " ".join(f"{v:.2f}" for v in sigma)
    return cell if trusted else f"{cell} (not trusted)"


def _xyz_cm(v: Sequence[float]) -> str:
    return f"{v[0]:+.2f} {v[1]:+.2f} {v[2]:+.2f}"


def _median_job_note(cases: list[dict]) -> list[str]:
    jobs = [c.get("timings", {}).get("total", 0.0) for c in cases]
    if not jobs:
        return []
    median = statistics.median(jobs)
    return [
        f"job (localize + reconstruct) median {median:.1f} s: "
        f"{PUBLISHED_JOB_S / max(median, 1e-9):.0f}x faster than the published "
        f"{PUBLISHED_JOB_S // 60} min {PUBLISHED_JOB_S % 60} s (MATLAB; a constant from the "
        "paper, not run here)"
    ]


def pipeline_tables(data: dict[str, Any]) -> list[Table]:
    """Tables of ``periscope bench pipeline``: localization, λ, seconds per stage."""
    cases = data.get("cases", [])
    seed = data.get("seed", 0)
    head = ["scene", "photons", "seed"]

    def key(c: dict) -> list[str]:
        return [c["scene"], f"{c['photons']:.0e}", f"{seed}"]

    within = sum(1 for c in cases if c["psnr_est_db"] - c["psnr_true_db"] >= -1.0)
    localization = Table(
        "localization (anchor; error = estimate - truth) and reconstruction (automatic lambda)",
        [
            *head,
            "err cm",
            "dx dy dz cm",
            "stage-1 cm",
            "PSNR est",
            "PSNR true",
            "diff dB",
            "est regist.",
            "SSIM est",
            "SSIM true",
        ],
        [
            [
                *key(c),
                f"{c['error_cm']:.2f}",
                _xyz_cm(c["error_axes_cm"]),
                f"{c['subspace_error_cm']:.2f}",
                f"{c['psnr_est_db']:.2f}",
                f"{c['psnr_true_db']:.2f}",
                f"{c['psnr_est_db'] - c['psnr_true_db']:+.2f}",
                f"{c['psnr_est_registered_db']:.2f}",
                f"{c['ssim_est']:.3f}",
                f"{c['ssim_true']:.3f}",
            ]
            for c in cases
        ],
        "accuracy",
        [
            f"seed {seed}: {within} of {len(cases)} images at the estimate within 1 dB of "
            "the image at the true position; largest error "
            + (f"{max(c['error_cm'] for c in cases):.2f} cm" if cases else "-"),
            "est regist.: the estimate's image moved back by the displacement its x, z error "
            "implies, against the truth (a diagnostic)",
        ],
    )
    lam = Table(
        "automatic lambda against the best of a fixed-lambda sweep (PSNR, dB)",
        [
            *head,
            "auto lambda R/G/B",
            "auto",
            "best lambda",
            "best",
            "gap",
            "auto@true",
            "best@true",
            "gap@true",
        ],
        [
            [
                *key(c),
                "/".join(f"{v:.0e}" for v in c["sweep_est"]["auto_lambda"]),
                f"{c['sweep_est']['auto_psnr_db']:.2f}",
                f"{c['sweep_est']['best_lambda']:.0e}",
                f"{c['sweep_est']['best_psnr_db']:.2f}",
                f"{c['sweep_est']['gap_db']:.2f}",
                f"{c['sweep_true']['auto_psnr_db']:.2f}",
                f"{c['sweep_true']['best_psnr_db']:.2f}",
                f"{c['sweep_true']['gap_db']:.2f}",
            ]
            for c in cases
        ],
        "accuracy",
    )
    seconds = Table(
        "seconds per stage",
        [
            *head,
            "simulate",
            "localize",
            "transport",
            "reconstruct",
            "job total",
            "sweeps",
            "peak MiB",
        ],
        [
            [
                *key(c),
                *(
                    f"{c['timings'].get(k, 0.0):.1f}"
                    for k in ("simulate", "localize", "transport", "reconstruct", "total")
                ),
                f"{c['timings'].get('sweep_est', 0) + c['timings'].get('sweep_true', 0):.1f}",
                _mib(c.get("peak_rss_bytes", 0)),
            ]
            for c in cases
        ],
        "performance",
        [
            f"shared: fine transport of the simulator {data.get('fine_transport_s', 0):.1f} s, "
            f"A and normal system at the true position {data.get('true_system_s', 0):.1f} s; "
            f"benchmark {data.get('total_s', 0):.0f} s, peak memory "
            f"{_mib(data.get('peak_rss_bytes', 0))} MiB (ru_maxrss)",
            *_median_job_note(cases),
        ],
    )
    return [localization, lam, seconds]


def _fitted_cell(case: dict[str, Any], none: str) -> str:
    """A case's fitted fall-off exponents ("v 18.14 h 1.02"), or ``none`` where it fitted none."""
    fitted = case.get("fitted_falloff", {})
    return " ".join(f"{axis[0]} {v:.2f}" for axis, v in fitted.items()) or none


def mismatch_tables(data: dict[str, Any]) -> list[Table]:
    """The table of ``periscope bench mismatch``: where each mismatch moves the estimate."""
    cases = data.get("cases", [])
    moved = [c["kind"] for c in cases if c["shift_norm_cm"] > 1.0]
    notes = [
        "moved: from the no-mismatch estimate; error: from the truth; stage-1: the subspace "
        "search before the model-fit refinements; PSNR true: reconstruction at the true position",
        f"benchmark {data.get('total_s', 0):.0f} s, peak memory "
        f"{_mib(data.get('peak_rss_bytes', 0))} MiB",
    ]
    if moved:
        notes.append(f"moved by more than 1 cm: {', '.join(moved)}")
    notes.append(
        "setup: the inversion's; fitted: the fall-off exponents its job fitted "
        "(`[emitter] fit_falloff`), – where it keeps the setup's; PSNR true with the setup's"
    )
    return [
        Table(
            "estimate under each mismatch (inversion with the setup named); offsets in cm",
            [
                "setup",
                "mismatch",
                "fitted",
                "estimate x y z (m)",
                "moved dx dy dz",
                "|moved|",
                "error dx dy dz",
                "|error|",
                "stage-1 |err|",
                "PSNR est",
                "PSNR true",
            ],
            [
                [
                    str(data.get("setup", "")),
                    c["kind"],
                    _fitted_cell(c, "–"),
                    " ".join(f"{v:.4f}" for v in c["estimate"]),
                    _xyz_cm(c["shift_cm"]),
                    f"{c['shift_norm_cm']:.2f}",
                    _xyz_cm(c["error_cm"]),
                    f"{c['error_norm_cm']:.2f}",
                    f"{sum(v * v for v in c['subspace_error_cm']) ** 0.5:.2f}",
                    f"{c['psnr_est_db']:.2f}",
                    f"{c['psnr_true_db']:.2f}",
                ]
                for c in cases
            ],
            "accuracy",
            notes,
        )
    ]


def transport_tables(data: dict[str, Any]) -> list[Table]:
    """The table of ``periscope bench transport``: the kernel against the NumPy oracle."""
    runs = ", ".join(f"{t:.3f}" for t in data.get("kernel_runs_s", []))
    rows = [
        ["model set-up", f"{data['build_s']:.3f}", "s", "once per setup: build, upload, sums W"],
        ["kernel warm-up", f"{data['warmup_s']:.3f}", "s", "first run, not in the median"],
        [
            "kernel",
            f"{data['kernel_s']:.3f}",
            "s",
            f"median of {len(data.get('kernel_runs_s', []))} ({runs})",
        ],
        ["throughput", f"{data['rays_per_s']:.3g}", "rays/s", "M*N*L / kernel time"],
    ]
    if data.get("gflops") is not None:
        rows.append(
            [
                "arithmetic",
                f"{data['gflops']:.1f}",
                "GFLOP/s",
                f"{data['flop_per_ray']:.0f} flop/ray of the direct evaluation; "
                f"{100 * data['peak_fraction']:.0f} % of {data['peak_gflops']:.0f} GFLOP/s peak",
            ]
        )
    else:
        rows.append(["arithmetic", "-", "GFLOP/s", "no flop model for the coverage sweep"])
    c = data.get("comparison")
    if data.get("oracle_s") is not None and data.get("ratio") is not None and c is not None:
        rows += [
            ["oracle", f"{data['oracle_s']:.3f}", "s", "NumPy, float64"],
            ["ratio", f"{data['ratio']:.1f}", "x", "oracle / kernel"],
            [
                "max rel diff",
                f"{c['max_rel_diff']:.1e}",
                "",
                f"max|A_k-A_o| / max|A_o|, worst at (m, n) = {tuple(c['worst_entry'])}, "
                f"{c['entries_over_1e4']} entries over 1e-4",
            ],
        ]
    rows.append(
        [
            "peak memory",
            _mib(data["peak_rss_bytes"]),
            "MiB",
            f"ru_maxrss; {_mib(data['peak_rss_kernel_bytes'])} MiB after the kernel runs",
        ]
    )
    (wr, wc), (sr, sc) = data["wall_shape"], data["scene_shape"]
    title = (
        f"transport A(p): {data['m']:,} x {data['n']:,} (wall {wr}x{wc}, scene {sr}x{sc}), "
        f"L = {data['l_samples']}, {data['triangles']} triangles, visibility "
        f"{data['visibility']}, device {data['device']}"
    )
    return [Table(title, ["quantity", "value", "unit", "note"], rows, "performance")]


def scaling_tables(data: dict[str, Any]) -> list[Table]:
    """The table of ``periscope bench scaling``: kernel time against M·N·L."""
    base = data["base"]

    def rays(pt: dict) -> int:
        return int(pt["m"] * pt["n"] * pt["l_samples"])

    rows = []
    for pt in [base, *data.get("points", [])]:
        (wr, wc), (sr, sc) = pt["wall_shape"], pt["scene_shape"]
        rows.append(
            [
                f"{wr}x{wc}",
                f"{sr}x{sc}",
                f"{pt['l_samples']}",
                f"{rays(pt):.3g}",
                f"{pt['setup_s']:.2f}",
                f"{pt['kernel_s']:.3f}",
                f"{1e9 * pt['kernel_s'] / rays(pt):.2f}",
                f"{pt['kernel_s'] / base['kernel_s']:.2f}",
                f"{rays(pt) / rays(base):.2f}",
            ]
        )
    return [
        Table(
            f"transport scaling, visibility {data['visibility']}, device {data['device']}",
            ["wall", "scene", "L", "M*N*L", "set-up s", "kernel s", "ns/ray", "time x", "MNL x"],
            rows,
            "performance",
            [f"peak memory {_mib(data['peak_rss_bytes'])} MiB (ru_maxrss)"],
        )
    ]


def video_tables(data: dict[str, Any]) -> list[Table]:
    """The table of ``periscope bench video``: frames per second with A cached."""
    iters = data.get("iterations") or []
    median_iters = f"{int(statistics.median(iters))}" if iters else "-"
    psnr = data.get("psnr_db") or [float("nan")]
    base_psnr = data.get("psnr_baseline_db") or [float("nan")]
    (wr, wc), (sr, sc) = data["wall_shape"], data["scene_shape"]
    rows = [
        ["set-up", f"{data['setup_s']:.2f}", "s", "A(p) and the normal system, once"],
        ["first frame", f"{data['first_frame_s']:.2f}", "s", "with the automatic lambda"],
        [
            "per frame",
            f"{1e3 * data['seconds_per_frame']:.0f}",
            "ms",
            f"median; {median_iters} iterations",
        ],
        ["frame rate", f"{data['frames_per_second']:.1f}", "fps", "frames per second"],
        ["baseline", f"{data['baseline_s_per_frame']:.2f}", "s", "per frame from scratch"],
        ["ratio", f"{data['ratio']:.0f}", "x", "baseline / cached per frame"],
        [
            "PSNR",
            f"{statistics.fmean(psnr):.2f}",
            "dB",
            f"cached, mean over frames (baseline {statistics.fmean(base_psnr):.2f} dB "
            f"on its {len(base_psnr)})",
        ],
        ["peak memory", _mib(data["peak_rss_bytes"]), "MiB", "ru_maxrss"],
    ]
    title = (
        f"video: {data['frames']} frames of '{data['scene']}' drifting, wall {wr}x{wc}, "
        f"scene {sr}x{sc}, {data['photons']:.0e} photo-electrons, device {data['device']}"
    )
    return [Table(title, ["quantity", "value", "unit", "note"], rows, "performance")]


def real_tables(data: dict[str, Any]) -> list[Table]:
    """Tables of ``periscope bench real``: each real capture against what is known of it."""
    cases = data.get("cases", [])

    def opt(v: float | None, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    def triple(vs: list[float] | None, fmt: str) -> str:
        return "-" if not vs else "/".join(format(v, fmt) for v in vs)

    mode = "known position" if data.get("known_position") else "whole job"
    accuracy = Table(
        f"real captures ({mode}): error against the recorded position, the image against "
        "the displayed one, the fit's misfit",
        [
            "capture",
            "err cm",
            "± cm",
            "dx dy dz cm",
            "σ x y z cm",
            "corr",
            "corr R/G/B",
            "PSNR dB",
            "published corr",
            "lambda R/G/B",
            "chi2/nu R/G/B",
            "held-out chi2/nu R/G/B",
            "rel. resid R/G/B",
            "fitted fall-off",
        ],
        [
            [
                c["name"],
                opt(c.get("error_cm"), ".2f"),
                opt(c.get("uncertainty_cm"), ".1f"),
                "-" if c.get("error_axes_cm") is None else _xyz_cm(c["error_axes_cm"]),
                _sigma_cell(c.get("sigma_cm"), c.get("trusted")),
                opt(c.get("correlation"), ".3f"),
                triple(c.get("correlation_channels"), ".2f"),
                opt(c.get("psnr_db"), ".2f"),
                opt(c.get("published_correlation"), ".2f"),
                triple(c["lambdas"], ".0e"),
                triple(c["chi2_nu"], ".1f"),
                triple(c.get("heldout_chi2"), ".2f"),
                triple(c["relative_residual"], ".2f"),
                _fitted_cell(c, "-"),
            ]
            for c in cases
        ],
        "accuracy",
        [
            "corr: Pearson correlation with the displayed image over all pixels and channels; "
            "PSNR after one least-squares gain for all channels; chi2/nu: the differenced "
            "data's misfit in units of the pixel noise estimated from the capture (1: the "
            "model explains the photo to its noise); held-out chi2/nu: the same for bands of "
            "wall columns predicted by a fit to the rest (the automatic lambda's "
            "cross-validation); fitted fall-off: the exponents fitted where the setup asks "
            "(`[emitter] fit_falloff`; v vertical, h horizontal)",
            *(
                f"{c['name']}: σ {c['uncertainty_reason']}"
                for c in cases
                if c.get("uncertainty_reason")
            ),
        ],
    )
    seconds = Table(
        f"real captures ({mode}): seconds per stage",
        ["capture", "load", "localize", "transport", "reconstruct", "job total"],
        [
            [
                c["name"],
                *(
                    f"{c['timings'].get(k, 0.0):.1f}"
                    for k in ("load", "localize", "transport", "reconstruct", "total")
                ),
            ]
            for c in cases
        ],
        "performance",
        [
            f"benchmark {data.get('total_s', 0):.0f} s, peak memory "
            f"{_mib(data.get('peak_rss_bytes', 0))} MiB"
        ],
    )
    return [accuracy, seconds]


#: Table builders by the ``benchmark`` field of a result.
BUILDERS: dict[str, Callable[[dict[str, Any]], list[Table]]] = {
    "pipeline": pipeline_tables,
    "mismatch": mismatch_tables,
    "transport": transport_tables,
    "scaling": scaling_tables,
    "video": video_tables,
    "real": real_tables,
    "throughput": throughput_tables,
    "meshes": mesh_tables,
    "honest": honest_tables,
}


def tables_for(data: dict[str, Any]) -> list[Table]:
    """The tables of one benchmark result (its JSON dict)."""
    kind = data.get("benchmark")
    if kind not in BUILDERS:
        raise ValueError(f"not a periscope benchmark result (benchmark = {kind!r})")
    tables = BUILDERS[kind](data)
    # what a run's reader must know that its figures do not say (its day's
    # machine, say), added to its file by hand: under every table of it
    for table in tables:
        table.notes.extend(str(note) for note in data.get("notes", []))
    return tables


def render_text(tables: Sequence[Table], *, indent: str = "  ") -> str:
    """Tables as plain-text columns: numbers right-aligned, the first column and words left."""
    blocks = []
    for t in tables:
        widths = [
            max(len(h), *(len(r[i]) for r in t.rows)) if t.rows else len(h)
            for i, h in enumerate(t.headers)
        ]

        left = {0} | {i for i, h in enumerate(t.headers) if h in TEXT_COLUMNS}

        def line(cells: list[str], widths: list[int] = widths, left: set[int] = left) -> str:
            out = [
                c.ljust(w) if i in left else c.rjust(w)
                for i, (c, w) in enumerate(zip(cells, widths, strict=True))
            ]
            return indent + "  ".join(out).rstrip()

        rule = indent + "  ".join("-" * w for w in widths)
        lines = [t.title, line(t.headers), rule, *(line(r) for r in t.rows)]
        blocks.append("\n".join(lines + [indent + n for n in t.notes]))
    return "\n\n".join(blocks)


def markdown_table(t: Table) -> str:
    def esc(cell: str) -> str:
        return cell.replace("|", "\\|")

    lines = [
        "| " + " | ".join(esc(h) for h in t.headers) + " |",
        "|"
        + "|".join(
            "---" if i == 0 or h in TEXT_COLUMNS else "---:" for i, h in enumerate(t.headers)
        )
        + "|",
        *("| " + " | ".join(esc(c) for c in r) + " |" for r in t.rows),
    ]
    notes = [f"- {n}" for n in t.notes]
    return "\n".join([f"**{t.title}**", "", *lines, *([""] + notes if notes else [])])


def describe_run(data: dict[str, Any]) -> str:
    """One line naming what was run, where and when (from the result's ``machine``)."""
    m = data.get("machine", {})
    cpu = m.get("cpu_model") or m.get("processor") or "unknown CPU"
    when = m.get("date", "date not recorded")
    what = data.get("benchmark", "?")
    detail = ""
    cases = data.get("cases", [])
    if what == "pipeline":
        wall = "x".join(str(v) for v in data.get("wall_shape", []))
        scenes = ", ".join(dict.fromkeys(c["scene"] for c in cases))
        photons = ", ".join(f"{p:.0e}" for p in dict.fromkeys(c["photons"] for c in cases))
        detail = (
            f", {data.get('setup')}, wall {wall}, {scenes} at {photons} photo-electrons, "
            f"{100 * data.get('ambient', 0):.0f} % ambient, noise seed {data.get('seed')}"
        )
    elif what == "real":
        mode = "known position" if data.get("known_position") else "whole job"
        detail = f" ({mode}), " + ", ".join(f"{c['name']} ({c['directory']})" for c in cases)
    elif what == "honest":
        detail = describe_honest(data)
    elif what == "mismatch":
        detail = f", {data.get('setup')}, scene {data.get('scene')}, {data.get('photons'):.0e}"
    return (
        f"`periscope bench {what}`{detail} — {cpu}, {m.get('cpus', '?')} CPUs, "
        f"Python {m.get('python', '?')}, {when}"
    )


def render_markdown(results: Sequence[dict[str, Any]], *, title: str, part: str | None) -> str:
    """A Markdown page of the tables of ``results`` (``part``: only that part's tables).

    Consecutive results of the same benchmark (the pipeline with two noise
    seeds, say) are merged into one table per kind, their rows
    concatenated and their notes kept.
    """
    out = [
        f"# {title}",
        "",
        "Made by `periscope bench markdown` from the benchmarks' JSON; do not edit by hand "
        "(re-run the benchmark and the command instead).",
        "",
        "Runs:",
        "",
        *(f"- {describe_run(d)}" for d in results),
        "",
    ]
    merged: list[Table] = []
    for data in results:
        for t in tables_for(data):
            if part is not None and t.part != part:
                continue
            same = next((m for m in merged if m.title == t.title and m.headers == t.headers), None)
            if same is None:
                merged.append(Table(t.title, t.headers, list(t.rows), t.part, list(t.notes)))
            else:
                same.rows.extend(t.rows)
                same.notes.extend(n for n in t.notes if n not in same.notes)
    out += [markdown_table(t) + "\n" for t in merged]
    return "\n".join(out).rstrip() + "\n"
