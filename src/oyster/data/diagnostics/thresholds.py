"""The thresholds of the data doctor (:mod:`oyster.data.diagnostics`), in one place.

Each constant says what it bounds and why; :func:`thresholds` lists them by name for the JSON
report of ``oyster check``.
"""

from __future__ import annotations

#: Frames whose points are read per log (evenly spaced, first and last included).
DEFAULT_FRAMES = 10

#: Road height at the ego origin, metres: a warning beyond the first, an error beyond the second.
#: A correct ego frame puts the road within a few centimetres of 0 (fit noise, camber); 0.5 m is
#: half a sensor mounting height, i.e. the origin was left at the sensor or on the vehicle.
GROUND_WARN_HEIGHT_M = 0.10
GROUND_ERROR_HEIGHT_M = 0.50
#: Road tilt against the ego x-y plane, degrees. Roads are rarely level (2 % camber is 1.1°, and a
#: level ego over a 2.5 % grade, as in the synthetic world, sees 1.4°), so the warning starts at 2°;
#: beyond 5° the sensor's mounting rotation was left out.
GROUND_WARN_TILT_DEG = 2.0
GROUND_ERROR_TILT_DEG = 5.0

#: Steps slower than this (m/s, 3-D) count as standing still (pose jitter of a parked car).
MIN_SPEED_MPS = 0.5
#: The median heading of motion must be within this of +x, degrees (turns, side slip and an
#: origin ahead of the rear axle move it by a few degrees; swapped axes by 90° or 180°).
MAX_HEADING_DEG = 25.0
#: The median climb angle of motion (against the x-y plane) must be within this, degrees.
MAX_CLIMB_DEG = 20.0
#: Mean resultant length of the moving steps' directions below which the motion has no direction
#: (random jitter, or poses that do not belong to the frames): a warning, not an error.
MIN_MOTION_CONSISTENCY = 0.7
#: A median moving speed above this (m/s, 216 km/h) means wrong pose or timestamp units.
MAX_SPEED_MPS = 60.0

#: A frame interval longer than this multiple of the median is a gap (dropped sweeps).
GAP_FACTOR = 3.0
#: Plausible median frame interval, seconds (LiDARs spin at 5-20 Hz; key frames at 1-2 Hz).
MIN_FRAME_INTERVAL_S = 0.01
MAX_FRAME_INTERVAL_S = 1.0

#: Tolerance of the pose rigidity test (|R R^T - I|, |det R - 1|, bottom row), as ``is_rigid``.
POSE_ATOL = 1e-4

#: Ground-truth boxes whose centre is within this BEV distance of the ego, metres, should almost
#: all hold a point; far boxes often hold none (occlusion, range), so only near ones are judged.
GT_NEAR_RANGE_M = 40.0
#: Warn when fewer than this share of the near boxes hold at least one point (AV2's sample: 97 %
#: near, 88 % overall): boxes and points in different frames, or a wrong yaw / z convention.
MIN_GT_WITH_POINTS = 0.5

_NAMES = ("GROUND_WARN_HEIGHT_M", "GROUND_ERROR_HEIGHT_M", "GROUND_WARN_TILT_DEG",
          "GROUND_ERROR_TILT_DEG", "MIN_SPEED_MPS", "MAX_HEADING_DEG", "MAX_CLIMB_DEG",
          "MIN_MOTION_CONSISTENCY", "MAX_SPEED_MPS", "GAP_FACTOR", "MIN_FRAME_INTERVAL_S",
          "MAX_FRAME_INTERVAL_S", "POSE_ATOL", "GT_NEAR_RANGE_M", "MIN_GT_WITH_POINTS")


def thresholds() -> dict[str, float]:
    """The thresholds by lower-case name (``"ground_warn_height_m"``, ...), as floats."""
    return {n.lower(): float(globals()[n]) for n in _NAMES}
