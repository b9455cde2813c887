"""Where the occluder stands: stage 1 (the paper's subspace score) and three refinements.

One module per stage (:mod:`.subspace`, :mod:`.valley`, :mod:`.tv_fit`,
:mod:`.evidence_fit`), the shared line searches in :mod:`.search`, the
position's uncertainty in :mod:`.uncertainty` and :mod:`.curvature`, and the
driver that composes them in :mod:`.driver`. A new stage is a new module
with its own frozen configuration, added to :class:`SearchSchedule`.
"""

from periscope.engine.localize.curvature import UncertaintyConfig, estimate_uncertainty
from periscope.engine.localize.driver import OccluderEstimate, SearchSchedule, localize_occluder
from periscope.engine.localize.evidence_fit import EvidenceConfig, polish_by_evidence
from periscope.engine.localize.search import lattice_step
from periscope.engine.localize.subspace import SubspaceConfig
from periscope.engine.localize.tv_fit import TVFitConfig, polish_by_tv_fit
from periscope.engine.localize.uncertainty import PositionUncertainty, shadow_scale
from periscope.engine.localize.valley import ValleyConfig, polish_position, scan_valley

__all__ = [
    "EvidenceConfig",
    "OccluderEstimate",
    "PositionUncertainty",
    "SearchSchedule",
    "SubspaceConfig",
    "TVFitConfig",
    "UncertaintyConfig",
    "ValleyConfig",
    "estimate_uncertainty",
    "lattice_step",
    "localize_occluder",
    "polish_by_evidence",
    "polish_by_tv_fit",
    "polish_position",
    "scan_valley",
    "shadow_scale",
]
