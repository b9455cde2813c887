"""The table of ``periscope bench meshes`` (:mod:`periscope.engine.bench.meshes`)."""

from __future__ import annotations

from typing import Any

from periscope.engine.bench.peak import DEFAULT_PEAK_GFLOPS, ray_casting_at_peak_s
from periscope.engine.bench.table import Table


def _ray_casting(pt: dict[str, Any], peak_gflops: float) -> str:
    """The direct evaluation's time at peak and the kernel's speed-up over it.

    Computed from the point's sizes where its run did not record it.
    """
    at_peak = pt.get("ray_casting_at_peak_s")
    if at_peak is None:
        rays = pt["m"] * pt["n"] * pt["subsamples"] ** 2
        at_peak = ray_casting_at_peak_s(rays, pt["triangles"], peak_gflops)
    return f"{at_peak:#.3g} ({at_peak / pt['kernel_s']:.2g}x)"


def mesh_tables(data: dict[str, Any]) -> list[Table]:
    """The table of ``periscope bench meshes``: time against triangles and wall."""
    rows = []
    peak = float(data.get("peak_gflops", DEFAULT_PEAK_GFLOPS))
    for pt in data["points"]:
        wr, wc = pt["wall_shape"]
        pairs = pt["m"] * pt["n"]
        rows.append(
            [
                f"{pt['triangles']}",
                f"{wr}x{wc}",
                f"{pt['subsamples'] ** 2}",
                f"{pt['setup_s']:.2f}",
                f"{pt['kernel_s']:.3f}",
                f"{1e9 * pt['kernel_s'] / pairs:.1f}",
                "-" if pt["open_kernel_s"] is None else f"{pt['open_kernel_s']:.3f}",
                f"{100 * pt['shadowed_fraction']:.1f}",
                _ray_casting(pt, peak),
            ]
        )
    return [
        Table(
            f"mesh transport (coverage), a closed sphere of {100 * data['diameter']:.1f} cm, "
            f"device {data['device']}",
            [
                "triangles",
                "wall",
                "L",
                "set-up s",
                "kernel s",
                "ns/pair",
                "open soup s",
                "shadow %",
                "ray casting at peak s",
            ],
            rows,
            "performance",
            [
                "ray casting at peak: M*N*L*(5 + 6T) flop at "
                f"{peak:.0f} GFLOP/s, the direct evaluation's best time, "
                "and the kernel's speed-up over it (the sweep has no fixed count per ray, so no "
                "fraction of peak of its own); open soup: the same sphere with no closed "
                "surface, '-' where not timed",
                f"peak memory {data['peak_rss_bytes'] / 2**20:.0f} MiB (ru_maxrss)",
            ],
        )
    ]
