"""How a job's stages divide its progress bar (no heavy imports: the service's API uses it)."""

from __future__ import annotations

#: Share of a whole job's progress per stage, as (start, end) fractions:
#: what progress bars and the service's progress field report.
STAGE_SHARES: dict[str, tuple[float, float]] = {
    # measured on a full-size job (letters 1e6, 2 cores, this round): 1.2,
    # 2.8, 13.3, 0 and 8.5 s of localization, then about 2.5 s of
    # transport and reconstruction
    "localize:coarse": (0.0, 0.04),
    "localize:refine": (0.04, 0.14),
    "localize:valley": (0.14, 0.61),
    "localize:polish": (0.61, 0.62),
    "localize:tv": (0.62, 0.91),
    "reconstruct": (0.91, 1.0),
}


def job_fraction(stage: str, fraction: float) -> float:
    """Overall progress in [0, 1] of a job that is ``fraction`` through ``stage``."""
    lo, hi = STAGE_SHARES.get(stage, (0.0, 1.0))
    return lo + (hi - lo) * min(max(fraction, 0.0), 1.0)
