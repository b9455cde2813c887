"""How a job's stages divide its progress bar (no heavy imports: the service's API uses it)."""

from __future__ import annotations

#: Share of a whole job's progress per stage, as (start, end) fractions:
#: what progress bars and the service's progress field report.
STAGE_SHARES: dict[str, tuple[float, float]] = {
    # measured on the full-size demo (2 cores): 1, 4.5, 14.5, 0 and 12 s
    # of localization, then 6 s of reconstruction
    "localize:coarse": (0.0, 0.03),
    "localize:refine": (0.03, 0.15),
    "localize:valley": (0.15, 0.53),
    "localize:polish": (0.53, 0.54),
    "localize:tv": (0.54, 0.85),
    "reconstruct": (0.85, 1.0),
}


def job_fraction(stage: str, fraction: float) -> float:
    """Overall progress in [0, 1] of a job that is ``fraction`` through ``stage``."""
    lo, hi = STAGE_SHARES.get(stage, (0.0, 1.0))
    return lo + (hi - lo) * min(max(fraction, 0.0), 1.0)
