"""What a real setup never knows exactly, fitted to the capture: the emitter's fall-off."""

from periscope.engine.calibrate.falloff import (
    FALLOFF_AXES,
    FalloffCalibration,
    FalloffFit,
    calibrate_falloff,
    heldout_misfit,
)

__all__ = [
    "FALLOFF_AXES",
    "FalloffCalibration",
    "FalloffFit",
    "calibrate_falloff",
    "heldout_misfit",
]
