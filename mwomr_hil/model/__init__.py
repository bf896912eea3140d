"""The paper's robot model (pure numpy): parameters, kinematics, dynamics."""

from .dynamics import A_matrix, D_from_d, feedforward_u, g, g_pinv, pose_accel, wheel_accel
from .kinematics import (NULL_SPACE, body_jacobian, global_accel, global_to_wheel, h, h_pinv,
                         h_prime, quaternion_to_yaw, rot, wheel_to_global, wrap_angle,
                         yaw_to_quaternion)
from .params import PAPER, RobotParams

__all__ = [
    "A_matrix", "D_from_d", "feedforward_u", "g", "g_pinv", "pose_accel", "wheel_accel",
    "NULL_SPACE",
    "body_jacobian", "global_accel", "global_to_wheel", "h", "h_pinv", "h_prime",
    "quaternion_to_yaw", "rot", "wheel_to_global", "wrap_angle", "yaw_to_quaternion",
    "PAPER", "RobotParams",
]
