"""Pose parameterisations: how a pose (R, t) becomes the vector the flow lives on.

Every parameterisation has the same interface (:class:`PoseParameterisation`): ``encode``
maps a rotation, a translation and the observed centroid of the object's points to a vector
``x`` of ``dim`` numbers, ``decode`` maps any vector (also one off the data manifold, as the
flow produces) back to a valid rotation and a translation. The translation part is always
``τ = (t − centroid) / translation_scale`` so that it is O(1) like the N(0, I) prior.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rfmpose.geometry import rotations as rot
from rfmpose.registry import register


class PoseParameterisation:
    """Base class: a rotation block of ``rot_dim`` numbers followed by 3 translation numbers.

    Args:
        translation_scale: Metres per unit of the translation block (s_t in docs/concepts.md).
    """

    rot_dim: int = 0

    def __init__(self, translation_scale: float = 0.1) -> None:
        if translation_scale <= 0:
            raise ValueError(f"translation_scale must be > 0, got {translation_scale}")
        self.translation_scale = float(translation_scale)

    @property
    def dim(self) -> int:
        """Length of the pose vector."""
        return self.rot_dim + 3

    def rotation_to_vector(self, rotation: Tensor) -> Tensor:
        """The rotation block for rotation matrices ``(..., 3, 3)``."""
        raise NotImplementedError

    def vector_to_rotation(self, vec: Tensor) -> Tensor:
        """Rotation matrices for (possibly unnormalised) rotation blocks ``(..., rot_dim)``."""
        raise NotImplementedError

    def encode(self, rotation: Tensor, translation: Tensor, centroid: Tensor) -> Tensor:
        """Pose vector ``(..., dim)`` of rotations ``(..., 3, 3)`` and translations ``(..., 3)``.

        Args:
            rotation: Object-to-camera rotations.
            translation: Object-to-camera translations in metres.
            centroid: Observed point centroids in metres, broadcastable to ``translation``.
        """
        tau = (translation - centroid) / self.translation_scale
        return torch.cat([self.rotation_to_vector(rotation), tau], dim=-1)

    def decode(self, x: Tensor, centroid: Tensor) -> tuple[Tensor, Tensor]:
        """Rotation ``(..., 3, 3)`` and translation ``(..., 3)`` of pose vectors ``(..., dim)``."""
        rotation = self.vector_to_rotation(x[..., : self.rot_dim])
        translation = x[..., self.rot_dim :] * self.translation_scale + centroid
        return rotation, translation

    def split(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The rotation block and the translation block of pose vectors."""
        return x[..., : self.rot_dim], x[..., self.rot_dim :]


@register("pose", "rot6d", aliases=("6d",))
class Rot6dPose(PoseParameterisation):
    """The paper's 9-D vector: first two columns of R (Gram–Schmidt back) and τ."""

    rot_dim = 6

    def rotation_to_vector(self, rotation: Tensor) -> Tensor:
        """First two columns of R, concatenated."""
        return rot.matrix_to_rot6d(rotation)

    def vector_to_rotation(self, vec: Tensor) -> Tensor:
        """Gram–Schmidt of the two 3-vectors."""
        return rot.rot6d_to_matrix(vec)


@register("pose", "quaternion", aliases=("quat",))
class QuaternionPose(PoseParameterisation):
    """Unit quaternion (xyzw) and τ: 7 numbers. Decoding normalises the quaternion.

    The encoded quaternion is put in the hemisphere ``w ≥ 0`` so the data distribution is one
    mode per rotation, not two.
    """

    rot_dim = 4

    def rotation_to_vector(self, rotation: Tensor) -> Tensor:
        """Unit quaternion with non-negative w."""
        q = rot.matrix_to_quat(rotation)
        return torch.where(q[..., 3:4] < 0, -q, q)

    def vector_to_rotation(self, vec: Tensor) -> Tensor:
        """Rotation of the normalised quaternion."""
        return rot.quat_to_matrix(vec)


@register("pose", "axis_angle", aliases=("rotvec",))
class AxisAnglePose(PoseParameterisation):
    """Rotation vector (axis × angle, radians) and τ: 6 numbers."""

    rot_dim = 3

    def rotation_to_vector(self, rotation: Tensor) -> Tensor:
        """Rotation vector of R."""
        return rot.matrix_to_axis_angle(rotation)

    def vector_to_rotation(self, vec: Tensor) -> Tensor:
        """Exponential map of the rotation vector."""
        return rot.axis_angle_to_matrix(vec)
