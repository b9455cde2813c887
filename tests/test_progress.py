"""Overall progress of a job: the command line's bar and the service's percent field."""

from __future__ import annotations

from periscope.engine.progress import STAGE_SHARES, job_fraction
from periscope.server.jobs_store import JobRecord
from periscope.server.views import percent

#: The stages a localizing job reports, in the order it reports them.
ORDER = [
    "localize:coarse",
    "localize:refine",
    "localize:valley",
    "localize:polish",
    "localize:calibrate",
    "localize:tv",
    "localize:evidence",
    "localize:uncertainty",
    "reconstruct",
]


def _record(stage: str, fraction: float, *, occluder=None) -> JobRecord:
    return JobRecord(
        id="0" * 32,
        seq=1,
        state="running",
        created=0.0,
        started=0.0,
        finished=None,
        stage=stage,
        fraction=fraction,
        attempts=1,
        failures=0,
        spec={"options": {"occluder": occluder}},
        summary=None,
        error_code=None,
        error_message=None,
    )


def test_every_stage_of_a_job_has_a_share_and_they_tile_the_bar() -> None:
    assert list(STAGE_SHARES) == ORDER
    spans = [STAGE_SHARES[s] for s in ORDER]
    assert spans[0][0] == 0.0 and spans[-1][1] == 1.0
    for (_, end), (start, _) in zip(spans, spans[1:], strict=False):
        assert start == end
    assert all(lo < hi for lo, hi in spans)
    assert job_fraction("localize:valley", 2.0) == STAGE_SHARES["localize:valley"][1]


def test_service_percent_never_goes_back_through_a_localizing_job() -> None:
    """Each stage the job reports maps into its own span (valley and tv included)."""
    seen = [percent(_record("ingest", 0.0)), percent(_record("ingest", 1.0))]
    for stage in ORDER:
        for fraction in (0.0, 0.5, 1.0):
            seen.append(percent(_record(stage, fraction)))
    assert seen == sorted(seen), seen
    assert seen[0] == 0.0 and seen[-1] == 100.0
    # stages are distinguishable: no two stages' middles collapse onto one value
    middles = [percent(_record(stage, 0.5)) for stage in ORDER]
    assert len(set(middles)) == len(middles)


def test_service_percent_of_a_job_with_a_known_occluder_spans_reconstruction() -> None:
    assert percent(_record("reconstruct", 0.0, occluder=[0.4, 0.5, 0.2])) == 1.0
    assert percent(_record("reconstruct", 1.0, occluder=[0.4, 0.5, 0.2])) == 100.0
