"""What the client hands back: a job's status and a finished job's result."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FINAL_STATES = frozenset({"succeeded", "failed", "cancelled"})


@dataclass(frozen=True)
class JobStatus:
    """A snapshot of a job (``GET /v1/jobs/{id}``).

    Attributes
    ----------
    id, state : str
        ``state`` is queued, running, succeeded, failed or cancelled.
    stage : str or None
        The pipeline stage last reported.
    fraction, percent : float
        Progress within the stage (0-1) and overall (0-100).
    error_code, error_message : str or None
        Why it failed.
    occluder_position : (x, y, z) or None
        Once succeeded.
    occluder_sigma_cm : (x, y, z) or None
        The position's standard deviation, cm, once succeeded and estimated.
    occluder_trusted : bool or None
        Whether every σ is within the scene patch's shadow (None: not estimated).
    warnings : tuple of str
        One line each (the capture's and the position's).
    raw : dict
        The whole JSON.
    """

    id: str
    state: str
    stage: str | None
    fraction: float
    percent: float
    error_code: str | None
    error_message: str | None
    occluder_position: tuple[float, float, float] | None
    raw: dict[str, Any] = field(repr=False)
    occluder_sigma_cm: tuple[float, float, float] | None = None
    occluder_trusted: bool | None = None
    warnings: tuple[str, ...] = ()

    @property
    def done(self) -> bool:
        """Whether the job reached a final state."""
        return self.state in FINAL_STATES

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> JobStatus:
        """Parse the server's job JSON."""
        progress = body.get("progress") or {}
        error = body.get("error") or {}
        pos = body.get("occluder_position")
        sigma = body.get("occluder_sigma_cm")
        return cls(
            id=body["id"],
            state=body["state"],
            stage=progress.get("stage"),
            fraction=float(progress.get("fraction") or 0.0),
            percent=float(progress.get("percent") or 0.0),
            error_code=error.get("code"),
            error_message=error.get("message"),
            occluder_position=(float(pos[0]), float(pos[1]), float(pos[2])) if pos else None,
            raw=body,
            occluder_sigma_cm=(float(sigma[0]), float(sigma[1]), float(sigma[2]))
            if sigma
            else None,
            occluder_trusted=body.get("occluder_trusted"),
            warnings=tuple(str(w) for w in body.get("warnings") or ()),
        )


@dataclass(frozen=True)
class Result:
    """A succeeded job's outputs.

    Attributes
    ----------
    job_id : str
    occluder_position : (x, y, z)
        Metres.
    scene : ndarray, float32 (rows, cols, 3)
        The reconstruction, linear.
    report_png, scene_png : bytes
        The report figure and the display image.
    raw : dict
        ``result.json``.
    """

    job_id: str
    occluder_position: tuple[float, float, float]
    scene: NDArray[np.float32]
    report_png: bytes = field(repr=False)
    scene_png: bytes = field(repr=False)
    raw: dict[str, Any] = field(repr=False)
    result_json: bytes = field(repr=False, default=b"")

    @classmethod
    def from_files(
        cls,
        job_id: str,
        *,
        result_json: bytes,
        scene_npy: bytes,
        scene_png: bytes,
        report_png: bytes,
    ) -> Result:
        """Build from the four downloaded files."""
        raw = json.loads(result_json)
        pos = raw["occluder_position"]
        scene = np.load(io.BytesIO(scene_npy), allow_pickle=False)
        return cls(
            job_id=job_id,
            occluder_position=(float(pos[0]), float(pos[1]), float(pos[2])),
            scene=scene,
            report_png=report_png,
            scene_png=scene_png,
            raw=raw,
            result_json=result_json,
        )

    @property
    def uncertainty(self) -> dict[str, Any] | None:
        """``result.json``'s ``uncertainty``: covariance (m²), σ and shadow scale (cm), trusted."""
        return self.raw.get("uncertainty")

    @property
    def warnings(self) -> list[str]:
        """``result.json``'s ``warnings``, one line each."""
        return [str(w) for w in self.raw.get("warnings") or []]

    def save(self, out_dir: str | Path) -> Path:
        """Write result.json, scene.npy, scene.png and report.png (as ``periscope run``)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_bytes(self.result_json or json.dumps(self.raw).encode())
        np.save(out / "scene.npy", self.scene)
        (out / "scene.png").write_bytes(self.scene_png)
        (out / "report.png").write_bytes(self.report_png)
        return out
