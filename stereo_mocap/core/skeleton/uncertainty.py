"""How well the frame's measurements fix each joint: its position's standard deviation.

The fit's Gauss-Newton normal matrix at the solution, ``J^T W J`` over the markers it used
plus the prior's information, is the inverse covariance of the pose parameters (to first
order). Through the kinematics' Jacobian that gives each joint's (3, 3) position covariance;
its largest standard deviation is how far the joint can move at one sigma's cost.

A joint measured in both views is fixed by its markers. One seen in one view is fixed across
that view's ray but only as well as the chain fixes it along the ray: a knee whose hip and
ankle are triangulated sits where its ray meets the circle the thigh and shank allow, while a
knee and ankle both seen in one view can swing in depth about the hip as far as the prior lets
them. A joint seen in no view is held by the prior alone.
"""

import numpy as np

from stereo_mocap.core.skeleton.cameras import CameraViews
from stereo_mocap.core.skeleton.fit import BodyPose
from stereo_mocap.core.skeleton.kinematics import NUM_PARAMS, BodyKinematics


def joint_sigmas_m(kinematics: BodyKinematics, views: CameraViews, pose: BodyPose,
                   used: np.ndarray, pixel_sigma_px: float, prior_sigma: np.ndarray
                   ) -> np.ndarray:
    """(16,) each joint's largest position standard deviation after the fit, metres.

    Args:
        kinematics: the person's forward kinematics.
        views: the cameras.
        pose: the fitted pose.
        used: (V, 16) bool, the markers the fit used.
        pixel_sigma_px: standard deviation of a marker centroid, pixels.
        prior_sigma: (27,) the prior's standard deviation of each parameter.
    """
    positions, _, jac = kinematics.forward(pose.root_position, pose.root_rotation, pose.dofs,
                                           jacobian=True)
    _, depth, pix_jac = views.project_with_jacobian(positions, jac)
    rows = pix_jac[used & (depth > 0)].reshape(-1, NUM_PARAMS)        # (2K, 27)
    information = rows.T @ rows / pixel_sigma_px ** 2
    information[np.diag_indices(NUM_PARAMS)] += 1.0 / np.square(prior_sigma)
    covariance = np.linalg.inv(information)
    joint_cov = np.einsum('jap,pq,jbq->jab', jac, covariance, jac)   # (16, 3, 3)
    return np.sqrt(np.linalg.eigvalsh(joint_cov)[:, -1])
