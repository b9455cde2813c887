"""A pipeline benchmark against a saved baseline: each case's time and accuracy, side by side.

Cases are matched by (scene, photo-electrons, noise seed). A case fails
when its job took more than ``max_slowdown`` longer than the baseline's
(relative) or its image at the estimate lost more than ``max_psnr_loss``
dB; the estimate's move (mm) and the PSNR change are reported for every
case, so that a refactoring can show it changed nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from periscope.engine.bench.tables import Table

#: Default tolerances of ``periscope bench pipeline --compare``.
MAX_SLOWDOWN = 0.10
MAX_PSNR_LOSS_DB = 0.5


@dataclass(frozen=True)
class Comparison:
    """The comparison of a run with its baseline.

    Attributes
    ----------
    table : Table
        One row per case found in both runs.
    failures : list of str
        One line per case over a tolerance (empty when all pass).
    missing : list of str
        Cases of the run that the baseline lacks (not compared).
    max_move_mm, max_psnr_change_db : float
        Over the matched cases: the largest distance between the two
        estimates (mm) and the largest |PSNR change| at the estimate (dB).
    """

    table: Table
    failures: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    max_move_mm: float = 0.0
    max_psnr_change_db: float = 0.0


def _key(data: dict[str, Any], case: dict[str, Any]) -> tuple[str, float, int]:
    return (str(case["scene"]), float(case["photons"]), int(data.get("seed", 0)))


def compare_pipeline(
    results: list[dict[str, Any]],
    baselines: list[dict[str, Any]],
    *,
    max_slowdown: float = MAX_SLOWDOWN,
    max_psnr_loss: float = MAX_PSNR_LOSS_DB,
) -> Comparison:
    """Compare pipeline results (JSON dicts) case by case with baseline results.

    Parameters
    ----------
    results, baselines : lists of dict
        ``periscope bench pipeline --json`` outputs; several of each may be
        given (say, one per noise seed).
    max_slowdown : float
        Largest allowed relative increase of a case's job time (0.1: 10 %).
    max_psnr_loss : float
        Largest allowed loss of PSNR at the estimate, dB.

    Returns
    -------
    Comparison
    """
    for d in (*results, *baselines):
        if d.get("benchmark") != "pipeline":
            raise ValueError(f"not a pipeline result (benchmark = {d.get('benchmark')!r})")
    base = {_key(d, c): c for d in baselines for c in d.get("cases", [])}
    rows, failures, missing = [], [], []
    max_move = max_change = 0.0
    for data in results:
        for case in data.get("cases", []):
            key = _key(data, case)
            label = f"{key[0]} {key[1]:.0e} seed {key[2]}"
            old = base.get(key)
            if old is None:
                missing.append(label)
                continue
            move_mm = 1e3 * math.dist(case["estimate"], old["estimate"])
            d_psnr = case["psnr_est_db"] - old["psnr_est_db"]
            t_new = case["timings"].get("total", 0.0)
            t_old = old["timings"].get("total", 0.0)
            ratio = t_new / t_old if t_old > 0 else float("inf")
            max_move = max(max_move, move_mm)
            max_change = max(max_change, abs(d_psnr))
            verdict = []
            if ratio > 1.0 + max_slowdown:
                verdict.append(f"{100 * (ratio - 1):.0f} % slower")
            if d_psnr < -max_psnr_loss:
                verdict.append(f"{-d_psnr:.2f} dB worse")
            if verdict:
                failures.append(f"{label}: {', '.join(verdict)}")
            rows.append(
                [
                    key[0],
                    f"{key[1]:.0e}",
                    f"{key[2]}",
                    f"{old['error_cm']:.3f}",
                    f"{case['error_cm']:.3f}",
                    f"{move_mm:.3f}",
                    f"{old['psnr_est_db']:.2f}",
                    f"{case['psnr_est_db']:.2f}",
                    f"{d_psnr:+.3f}",
                    f"{t_old:.1f}",
                    f"{t_new:.1f}",
                    f"{ratio:.2f}",
                    "; ".join(verdict) or "ok",
                ]
            )
    notes = [
        f"tolerances: job time at most {100 * max_slowdown:.0f} % longer, PSNR at the "
        f"estimate at most {max_psnr_loss:.2f} dB lower; largest move of the estimate "
        f"{max_move:.3f} mm, largest PSNR change {max_change:.3f} dB"
    ]
    if missing:
        notes.append(f"not in the baseline (not compared): {', '.join(missing)}")
    table = Table(
        "against the baseline (error cm, PSNR at the estimate dB, job seconds)",
        [
            "scene",
            "photons",
            "seed",
            "err base",
            "err now",
            "moved mm",
            "PSNR base",
            "PSNR now",
            "dPSNR",
            "s base",
            "s now",
            "time x",
            "verdict",
        ],
        rows,
        "performance",
        notes,
    )
    return Comparison(table, failures, missing, max_move, max_change)
