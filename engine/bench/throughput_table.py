"""The tables of ``periscope bench throughput`` (see :mod:`periscope.engine.bench.tables`)."""

from __future__ import annotations

from typing import Any

from periscope.engine.bench.table import Table


def throughput_tables(data: dict[str, Any]) -> list[Table]:
    """Tables of ``periscope bench throughput``: jobs per minute by workers, and beyond."""
    rows = [
        [
            str(p["workers"]),
            str(p["jobs"]),
            f"{p['wall_s']:.1f}",
            f"{p['jobs_per_minute']:.1f}",
            f"{p['job_s']:.2f}",
            f"{p['speedup']:.2f}",
            f"{p['vs_baseline']:.2f}",
        ]
        for p in data["points"]
    ]
    (wr, wc), (sr, sc) = data["wall_shape"], data["scene_shape"]
    title = (
        f"throughput: jobs on a Dask cluster, {data['setup']} wall {wr}x{wc}, scene {sr}x{sc}, "
        f"device {data['device']}" + ("" if data.get("localize", True) else ", position known")
    )
    jobs = Table(
        title,
        ["workers", "jobs", "wall s", "jobs/min", "one job s", "speed-up", "vs here"],
        rows,
        "performance",
        [
            f"one job in this process (result files included): {data['baseline_job_s']:.2f} s "
            f"({60 / data['baseline_job_s']:.1f} jobs/min), the 'vs here' baseline; "
            f"the cluster's estimate is {data['error_mm']:.2f} mm from the truth",
            *(
                [
                    "one-minute load average before and after: "
                    + " and ".join(f"{v:.1f}" for v in data["load_average"])
                ]
                if data.get("load_average")
                else []
            ),
        ],
    )
    per_task = max(float(data["task_overhead_s"]), 1e-9)
    scheduler = 60.0 / (per_task * data["tasks_per_job"])
    network = 60.0 * data["link_bytes_per_s"] / max(int(data["bytes_per_job"]), 1)
    one = data["points"][0]["jobs_per_minute"]
    cost = [
        [f"task {k}", f"{1e3 * v:.0f}", "ms", "median compute"] for k, v in data["task_s"].items()
    ]
    cost += [
        ["scheduler", f"{1e3 * per_task:.1f}", "ms", "per empty task, round trip"],
        ["inputs", f"{data['bytes_inputs'] / 1e3:.0f}", "kB", "setup and measurement, scattered"],
        ["result", f"{data['bytes_result'] / 1e3:.0f}", "kB", "to the rendering task"],
        ["files", f"{data['bytes_files'] / 1e3:.0f}", "kB", "returned to the service"],
        [
            "scheduler ceiling",
            f"{scheduler:.0f}",
            "jobs/min",
            f"{data['tasks_per_job']} tasks a job",
        ],
        ["network ceiling", f"{network:.0f}", "jobs/min", "all bytes over one 1 Gbit/s link"],
        [
            "workers to reach it",
            f"{min(scheduler, network) / one:.0f}",
            "workers",
            f"at {one:.1f} jobs/min each (one worker here)",
        ],
    ]
    beyond = Table(
        "throughput past one machine: per-task cost and bytes moved per job",
        ["quantity", "value", "unit", "note"],
        cost,
        "performance",
        [
            "jobs are independent: with workers on more machines, jobs per minute grow "
            "with the workers until the lower ceiling",
        ],
    )
    return [jobs, beyond]
