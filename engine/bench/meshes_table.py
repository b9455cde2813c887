"""The table of ``periscope bench meshes`` (:mod:`periscope.engine.bench.meshes`)."""

from __future__ import annotations

from typing import Any

from periscope.engine.bench.table import Table


def mesh_tables(data: dict[str, Any]) -> list[Table]:
    """The table of ``periscope bench meshes``: time against triangles and wall."""
    rows = []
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
                f"{pt['open_kernel_s']:.3f}",
                f"{100 * pt['shadowed_fraction']:.1f}",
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
            ],
            rows,
            "performance",
            [f"peak memory {data['peak_rss_bytes'] / 2**20:.0f} MiB (ru_maxrss)"],
        )
    ]
