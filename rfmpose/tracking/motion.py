"""An instance's motion between two frames, from its observed clouds alone (no network).

:func:`register` aligns the previous frame's cloud of an instance to this frame's by ICP
(Open3D's point-to-plane ICP, started from the centroids' offset). The tracker carries the
previous pose by that motion before the warm-started flow refines it (``track.motion=icp``):
the seed then moves with the object and the camera, where the centroid re-centring keeps the
previous rotation. :func:`smooth` averages the network's per-frame estimates about that motion
(``track.smoothing``).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

#: What ``track.motion`` may name.
MOTIONS = ("centroid", "icp")


def register(previous: np.ndarray, current: np.ndarray, distance: float = 0.01, points: int = 256,
             iterations: int = 15) -> tuple[np.ndarray, np.ndarray]:
    """The rigid motion ``(R (3, 3), t (3,))`` with ``current ≈ previous @ R.T + t``.

    Args:
        previous: The instance's cloud in the previous frame ``(N, 3)``, metres.
        current: Its cloud in this frame ``(M, 3)``.
        distance: ICP's largest correspondence distance (metres).
        points: ICP reads the first this many points of each cloud (tracking's samples are in
            random order): its cost grows with them, its accuracy hardly beyond a few hundred.
        iterations: ICP's largest number of iterations.

    Falls back to the centroids' offset (no rotation) where ICP matches fewer than a third of
    the points or fails.
    """
    import open3d as o3d

    previous = np.asarray(previous, dtype=np.float64)[:points]
    current = np.asarray(current, dtype=np.float64)[:points]
    offset = current.mean(0) - previous.mean(0)
    src, tgt = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    src.points, tgt.points = o3d.utility.Vector3dVector(previous), o3d.utility.Vector3dVector(current)
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(10))
    init = np.eye(4)
    init[:3, 3] = offset
    reg = o3d.pipelines.registration
    result = reg.registration_icp(src, tgt, distance, init, reg.TransformationEstimationPointToPlane(),
                                  reg.ICPConvergenceCriteria(max_iteration=int(iterations)))
    T = np.asarray(result.transformation)
    if result.fitness < 1 / 3 or not np.isfinite(T).all():
        return np.eye(3), offset
    return T[:3, :3].copy(), T[:3, 3].copy()


#: Where the network's estimate and the carried pose differ by more than this (degrees, after
#: the symmetric categories' free turn), :func:`smooth` does not average them: the estimate is
#: either an outlier or a pose the carried one had wrong (a handle that came into view on
#: another side), and the tracker tells them apart by whether it persists.
SMOOTHING_GAP_DEG = 15.0


def smooth(R_carried: Tensor, t_carried: Tensor, R_est: Tensor, t_est: Tensor, weight: float,
           symmetric: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The carried pose moved ``weight`` of the way towards the network's estimate (batched).

    Args:
        R_carried: The previous pose carried to this frame ``(B, 3, 3)``.
        t_carried: ``(B, 3)``.
        R_est: This frame's estimate ``(B, 3, 3)``.
        t_est: ``(B, 3)``.
        weight: In (0, 1]: 1 gives the estimate, smaller values average over about
            ``2 / weight − 1`` frames (an exponential moving average of the per-frame estimates
            about the carried motion).
        symmetric: ``(B,)`` bool: instances symmetric about their y axis, whose estimate is first
            turned about that axis to the carried pose's azimuth (which carries no information).

    Returns:
        ``(R (B, 3, 3), t (B, 3), far (B,))``: ``far`` marks the rows whose rotations differ by
        more than :data:`SMOOTHING_GAP_DEG`; their ``R`` is the estimate's (the translation is
        averaged in every row).
    """
    from rfmpose.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle, rotation_about_y

    R_est = R_est.clone()
    rel = R_carried.transpose(-1, -2) @ R_est
    # the turn about y that brings the estimate closest to the carried pose: max of trace(rel · R_y(φ))
    phi = torch.atan2(rel[:, 2, 0] - rel[:, 0, 2], rel[:, 0, 0] + rel[:, 2, 2])
    R_est[symmetric] = R_est[symmetric] @ rotation_about_y(phi[symmetric])
    step = matrix_to_axis_angle(R_carried.transpose(-1, -2) @ R_est)
    R = R_carried @ axis_angle_to_matrix(weight * step)
    t = t_carried + weight * (t_est - t_carried)
    far = torch.rad2deg(step.norm(dim=-1)) > SMOOTHING_GAP_DEG
    R[far] = R_est[far]
    return R, t, far
