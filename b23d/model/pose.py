"""Pose estimation from pixel-point matches: OpenCV's PnP + RANSAC (P3P minimal solver), refined on inliers.

An ``nn.Module`` only so that a forward hook can capture its :class:`PoseEstimate`; it has no parameters and
runs on CPU NumPy copies (OpenCV), returning tensors on the input's device. It never raises on bad
geometry: too few matches, non-finite or degenerate input, or an OpenCV failure give ``success=False``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

from b23d.geometry import make_transform
from b23d.model.outputs import TensorContainer

_MINIMAL_SAMPLE = 4  # OpenCV's P3P needs a fourth point to pick among its solutions


@dataclass
class PoseEstimate(TensorContainer):
    transform: torch.Tensor | None  # (4, 4) cloud -> camera; None when the estimate failed
    inliers: torch.Tensor  # (M,) bool, reprojection error below the threshold under `transform`
    success: bool
    num_inliers: int


class PnPRansac(nn.Module):
    """Args:
    reprojection_error: RANSAC inlier threshold in pixels (2D3D-MATR: 8).
    iterations: RANSAC iteration cap (50 000); OpenCV stops earlier once ``confidence`` is reached.
    confidence: RANSAC confidence (0.99).
    min_correspondences: fewer finite matches than this (and never fewer than 4) fail at once.
    refine: Levenberg-Marquardt refinement on the RANSAC inliers (cv2.solvePnPRefineLM).
    seed: reseed OpenCV's global RNG before each solve, so the same matches give the same pose
        (None leaves OpenCV's RNG alone).
    """

    def __init__(
        self,
        reprojection_error: float = 8.0,
        iterations: int = 50000,
        confidence: float = 0.99,
        min_correspondences: int = 4,
        refine: bool = True,
        seed: int | None = 0,
    ) -> None:
        super().__init__()
        if reprojection_error <= 0 or iterations < 1 or not 0.0 < confidence < 1.0:
            raise ValueError(
                f"PnPRansac: need reprojection_error > 0, iterations >= 1, 0 < confidence < 1; got "
                f"{reprojection_error}, {iterations}, {confidence}"
            )
        self.reprojection_error = float(reprojection_error)
        self.iterations = int(iterations)
        self.confidence = float(confidence)
        self.min_correspondences = max(int(min_correspondences), _MINIMAL_SAMPLE)
        self.refine = refine
        self.seed = seed

    def extra_repr(self) -> str:
        return (
            f"reprojection_error={self.reprojection_error}, iterations={self.iterations}, "
            f"confidence={self.confidence}, min_correspondences={self.min_correspondences}, "
            f"refine={self.refine}"
        )

    def forward(self, pixels: torch.Tensor, points: torch.Tensor, intrinsics: torch.Tensor) -> PoseEstimate:
        """Estimate the cloud -> camera transform.

        Args:
            pixels: (M, 2) (u, v) image coordinates of the matches (integer = pixel centre).
            points: (M, 3) matched points in the cloud frame.
            intrinsics: (3, 3) pinhole matrix of the image.

        Returns:
            :class:`PoseEstimate`; ``transform`` in ``points``' floating dtype on its device.
        """
        if pixels.ndim != 2 or pixels.shape[1] != 2 or points.shape != (pixels.shape[0], 3):
            raise ValueError(
                f"PnPRansac: pixels must be (M, 2) and points (M, 3), got {tuple(pixels.shape)} and "
                f"{tuple(points.shape)}"
            )
        if intrinsics.shape != (3, 3):
            raise ValueError(f"PnPRansac: intrinsics must be (3, 3), got {tuple(intrinsics.shape)}")
        device = points.device
        dtype = points.dtype if points.is_floating_point() else torch.float32
        count = pixels.shape[0]

        def failed() -> PoseEstimate:
            return PoseEstimate(None, torch.zeros(count, dtype=torch.bool, device=device), False, 0)

        object_points = points.detach().cpu().double().numpy()  # (M, 3)
        image_points = pixels.detach().cpu().double().numpy()  # (M, 2)
        camera = intrinsics.detach().cpu().double().numpy()
        finite = np.isfinite(object_points).all(1) & np.isfinite(image_points).all(1)  # (M,)
        if finite.sum() < self.min_correspondences or not np.isfinite(camera).all():
            return failed()

        # 1. RANSAC with the P3P minimal solver.
        usable = np.flatnonzero(finite)
        if self.seed is not None:
            cv2.setRNGSeed(self.seed)
        try:
            found, rvec, tvec, ransac_inliers = cv2.solvePnPRansac(
                object_points[usable],
                image_points[usable],
                camera,
                None,
                iterationsCount=self.iterations,
                reprojectionError=self.reprojection_error,
                confidence=self.confidence,
                flags=cv2.SOLVEPNP_P3P,
            )
        except cv2.error:
            return failed()
        if not found or ransac_inliers is None or len(ransac_inliers) < _MINIMAL_SAMPLE:
            return failed()

        # 2. Refinement on the RANSAC inliers (keeps the RANSAC pose if OpenCV refuses).
        if self.refine:
            chosen = usable[ransac_inliers.ravel()]
            try:
                rvec, tvec = cv2.solvePnPRefineLM(
                    object_points[chosen], image_points[chosen], camera, None, rvec.copy(), tvec.copy()
                )
            except cv2.error:
                pass
        if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            return failed()

        # 3. Inliers under the final pose: in front of the camera and within the reprojection threshold.
        rotation, _ = cv2.Rodrigues(rvec)
        transform = make_transform(rotation, tvec.ravel())
        camera_points = object_points[usable] @ rotation.T + tvec.ravel()  # (U, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            projected = camera_points @ camera.T
            projected = projected[:, :2] / projected[:, 2:]
            error = np.linalg.norm(projected - image_points[usable], axis=1)
        inliers = np.zeros(count, dtype=bool)
        inliers[usable] = (camera_points[:, 2] > 0) & (error < self.reprojection_error)
        num_inliers = int(inliers.sum())
        if num_inliers < _MINIMAL_SAMPLE:
            return failed()
        return PoseEstimate(
            transform=torch.as_tensor(transform, dtype=dtype, device=device),
            inliers=torch.as_tensor(inliers, device=device),
            success=True,
            num_inliers=num_inliers,
        )


__all__ = ["PnPRansac", "PoseEstimate"]
