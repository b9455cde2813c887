"""How a job's stages divide its progress bar (no heavy imports: the service's API uses it)."""

from __future__ import annotations

#: Share of a whole job's progress per stage, as (start, end) fractions:
#: what progress bars and the service's progress field report.
STAGE_SHARES: dict[str, tuple[float, float]] = {
    # measured on a full-size job (bars 1e6, 2 cores): about 28 s for stages
    # 1-3 (coarse, refine, valley, polish and tv: 1.2, 2.8, 13.3, 0 and 8.5 s),
    # 24 s for stage 4 (the evidence, ~70 evaluations), the position's
    # uncertainty (13 more evaluations: about 4 s at stage 4's rate), then
    # about 2.5 s of transport and reconstruction
    "localize:coarse": (0.0, 0.02),
    "localize:refine": (0.02, 0.08),
    "localize:valley": (0.08, 0.34),
    "localize:polish": (0.34, 0.345),
    # only where the setup asks for the fall-off to be fitted
    "localize:calibrate": (0.345, 0.35),
    "localize:tv": (0.35, 0.51),
    "localize:evidence": (0.51, 0.88),
    "localize:uncertainty": (0.88, 0.95),
    "reconstruct": (0.95, 1.0),
}


def job_fraction(stage: str, fraction: float) -> float:
    """Overall progress in [0, 1] of a job that is ``fraction`` through ``stage``."""
    lo, hi = STAGE_SHARES.get(stage, (0.0, 1.0))
    return lo + (hi - lo) * min(max(fraction, 0.0), 1.0)
