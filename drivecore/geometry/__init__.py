"""SE(2)/SE(3) transforms and polyline helpers (numpy only).

Transforms are named ``<to>_from_<from>``: ``ego_from_world`` maps world coordinates into the
ego frame. Yaw is counter-clockwise from +x and wrapped to (-pi, pi].
"""

from drivecore.geometry.polyline import (
    arc_length,
    clip01,
    headings,
    project_to_polyline,
    resample_polyline,
    segment_lengths,
)
from drivecore.geometry.se import (
    SE2,
    compose_se3,
    invert_se3,
    matrix_from_quat_wxyz,
    quat_from_yaw,
    quat_wxyz_from_matrix,
    se3_from_quat_translation,
    transform_points_se3,
    wrap_angle,
    yaw_from_quat_wxyz,
)

__all__ = [
    "SE2",
    "arc_length",
    "clip01",
    "compose_se3",
    "headings",
    "invert_se3",
    "matrix_from_quat_wxyz",
    "project_to_polyline",
    "quat_from_yaw",
    "quat_wxyz_from_matrix",
    "resample_polyline",
    "segment_lengths",
    "se3_from_quat_translation",
    "transform_points_se3",
    "wrap_angle",
    "yaw_from_quat_wxyz",
]
