"""Ground floor: SE(3)/SO(3), quaternion orders, NED<->camera, the pinhole camera, the motion field.

No file I/O here. torch is never imported at module level: functions accept numpy arrays, and those
documented as such also accept torch tensors.
"""

from nfvo.geometry.camera import Camera
from nfvo.geometry.lie import (
    compose,
    inverse,
    matrix_to_quat,
    matrix_to_tq,
    quat_to_matrix,
    relative_poses,
    rotation_angle,
    so3_exp,
    so3_log,
    tq_to_matrix,
)
from nfvo.geometry.motion import (
    A_matrix,
    B_matrix,
    discrete_from_velocity,
    gradient_rows,
    motion_field,
    normal_flow_magnitude,
    rotational_normal_flow,
    tangent_basis,
    velocity_from_discrete,
)
from nfvo.geometry.ned import camera_to_ned, ned_to_camera

__all__ = [
    "Camera",
    "compose",
    "matrix_to_quat",
    "quat_to_matrix",
    "inverse",
    "matrix_to_tq",
    "relative_poses",
    "rotation_angle",
    "so3_exp",
    "so3_log",
    "tq_to_matrix",
    "A_matrix",
    "B_matrix",
    "gradient_rows",
    "tangent_basis",
    "motion_field",
    "normal_flow_magnitude",
    "rotational_normal_flow",
    "discrete_from_velocity",
    "velocity_from_discrete",
    "ned_to_camera",
    "camera_to_ned",
]
