"""The device's peak rate, and what the direct ray casting would need at it.

Pure arithmetic, shared by the benchmarks and their tables (which import no
OpenCL).
"""

from __future__ import annotations

#: The peak single-precision rate assumed for a device, GFLOP/s: two
#: AVX2/FMA cores at about 2.5 GHz.
DEFAULT_PEAK_GFLOPS = 160.0


def ray_casting_flop(triangles: int) -> float:
    """Floating-point operations per ray of point-sampled ray casting past ``triangles``.

    5 for the radiometric weight (add, multiply-add, square, divide,
    accumulate) plus 6 per triangle (three edge functions of two
    multiply-adds).
    """
    return 5.0 + 6.0 * triangles


def ray_casting_at_peak_s(rays: int, triangles: int, peak_gflops: float) -> float:
    """Seconds that ``rays`` of ray casting past ``triangles`` need at ``peak_gflops``.

    rays · :func:`ray_casting_flop` / (10⁹ ``peak_gflops``): the direct
    evaluation's best time.
    """
    return rays * ray_casting_flop(triangles) / (1e9 * peak_gflops)
