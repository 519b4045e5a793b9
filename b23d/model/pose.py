"""Pose estimation from pixel-point matches: robust PnP, refined on the inliers.

Two solvers, chosen by ``PoseConfig.solver``:

- ``"opencv-p3p"`` (the 2D3D-MATR reference): ``cv2.solvePnPRansac`` with the P3P minimal solver, then
  Levenberg-Marquardt (``cv2.solvePnPRefineLM``) on the RANSAC inliers.
- ``"poselib"``: PoseLib's LO-RANSAC (P3P samples, local optimisation of each new best model, early
  stopping by its own inlier-ratio bound), then its robust (Cauchy) bundle adjustment on the inliers.
  Several times faster than OpenCV at the same threshold (benchmarks/bench_pnp.py).

An ``nn.Module`` only so that a forward hook can capture its :class:`PoseEstimate`; it has no parameters and
runs on CPU NumPy copies, returning tensors on the input's device. It never raises on bad geometry: too
few matches, non-finite or degenerate input, a solver failure or a missing ``poselib`` give
``success=False`` with the reason in ``PoseEstimate.failure``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import nn

from b23d.geometry import make_transform
from b23d.model.container import TensorContainer

_MINIMAL_SAMPLE = 4  # P3P needs a fourth point to pick among its solutions
SOLVERS = ("opencv-p3p", "poselib")


@dataclass
class PoseEstimate(TensorContainer):
    transform: torch.Tensor | None  # (4, 4) cloud -> camera; None when the estimate failed
    inliers: torch.Tensor  # (M,) bool, reprojection error below the threshold under `transform`
    success: bool
    num_inliers: int
    failure: str = ""  # why the estimate failed, one line; "" on success


class _SolverFailure(Exception):
    """A solver found no usable pose; the message becomes ``PoseEstimate.failure``."""


class PnPRansac(nn.Module):
    """Args:
    reprojection_error: RANSAC inlier threshold in pixels (2D3D-MATR: 8).
    iterations: RANSAC iteration cap (50 000); both solvers stop earlier once ``confidence`` is reached.
    confidence: RANSAC confidence (0.99).
    min_correspondences: fewer finite matches than this (and never fewer than 4) fail at once.
    refine: refine on the RANSAC inliers (OpenCV: Levenberg-Marquardt; poselib: bundle adjustment).
    seed: the RANSAC seed, so the same matches give the same pose (OpenCV: its global RNG is reseeded
        before each solve; None leaves it alone. poselib: its per-call seed, 0 when None).
    solver: ``"opencv-p3p"`` (the reference) or ``"poselib"`` (LO-RANSAC).
    """

    def __init__(
        self,
        reprojection_error: float = 8.0,
        iterations: int = 50000,
        confidence: float = 0.99,
        min_correspondences: int = 4,
        refine: bool = True,
        seed: int | None = 0,
        solver: str = "opencv-p3p",
    ) -> None:
        super().__init__()
        if reprojection_error <= 0 or iterations < 1 or not 0.0 < confidence < 1.0:
            raise ValueError(
                f"PnPRansac: need reprojection_error > 0, iterations >= 1, 0 < confidence < 1; got "
                f"{reprojection_error}, {iterations}, {confidence}"
            )
        if solver not in SOLVERS:
            raise ValueError(f"PnPRansac: unknown solver {solver!r}; valid: {', '.join(SOLVERS)}")
        self.reprojection_error = float(reprojection_error)
        self.iterations = int(iterations)
        self.confidence = float(confidence)
        self.min_correspondences = max(int(min_correspondences), _MINIMAL_SAMPLE)
        self.refine = refine
        self.seed = seed
        self.solver = solver

    @classmethod
    def from_config(cls, config) -> PnPRansac:
        """The estimator a :class:`b23d.config.PoseConfig` describes."""
        return cls(
            reprojection_error=config.reprojection_error,
            iterations=config.iterations,
            confidence=config.confidence,
            refine=config.refine,
            min_correspondences=config.min_correspondences,
            solver=config.solver,
        )

    def extra_repr(self) -> str:
        return (
            f"solver={self.solver!r}, reprojection_error={self.reprojection_error}, "
            f"iterations={self.iterations}, confidence={self.confidence}, "
            f"min_correspondences={self.min_correspondences}, refine={self.refine}"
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

        def failed(reason: str) -> PoseEstimate:
            return PoseEstimate(None, torch.zeros(count, dtype=torch.bool, device=device), False, 0, reason)

        object_points = points.detach().cpu().double().numpy()  # (M, 3)
        image_points = pixels.detach().cpu().double().numpy()  # (M, 2)
        camera = intrinsics.detach().cpu().double().numpy()
        finite = np.isfinite(object_points).all(1) & np.isfinite(image_points).all(1)  # (M,)
        if not np.isfinite(camera).all():
            return failed("non-finite intrinsics")
        if finite.sum() < self.min_correspondences:
            return failed(f"{int(finite.sum())} finite correspondences, need {self.min_correspondences}")

        # 1-2. Robust estimate on the finite matches, refined on its inliers.
        usable = np.flatnonzero(finite)
        solve = self._solve_opencv if self.solver == "opencv-p3p" else self._solve_poselib
        try:
            rotation, translation = solve(object_points[usable], image_points[usable], camera)
        except _SolverFailure as error:
            return failed(str(error))
        if not (np.isfinite(rotation).all() and np.isfinite(translation).all()):
            return failed(f"{self.solver}: non-finite pose")

        # 3. Inliers under the final pose: in front of the camera and within the reprojection threshold.
        transform = make_transform(rotation, translation)
        camera_points = object_points[usable] @ rotation.T + translation  # (U, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            projected = camera_points @ camera.T
            projected = projected[:, :2] / projected[:, 2:]
            error = np.linalg.norm(projected - image_points[usable], axis=1)
        inliers = np.zeros(count, dtype=bool)
        inliers[usable] = (camera_points[:, 2] > 0) & (error < self.reprojection_error)
        num_inliers = int(inliers.sum())
        if num_inliers < _MINIMAL_SAMPLE:
            return failed(f"{self.solver}: {num_inliers} final-pose inliers, need {_MINIMAL_SAMPLE}")
        return PoseEstimate(
            transform=torch.as_tensor(transform, dtype=dtype, device=device),
            inliers=torch.as_tensor(inliers, device=device),
            success=True,
            num_inliers=num_inliers,
        )

    def _solve_opencv(
        self, object_points: np.ndarray, image_points: np.ndarray, camera: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The reference: RANSAC with P3P, then LM on the inliers. Returns (R (3, 3), t (3,))."""
        if self.seed is not None:
            cv2.setRNGSeed(self.seed)
        try:
            found, rvec, tvec, ransac_inliers = cv2.solvePnPRansac(
                object_points,
                image_points,
                camera,
                None,
                iterationsCount=self.iterations,
                reprojectionError=self.reprojection_error,
                confidence=self.confidence,
                flags=cv2.SOLVEPNP_P3P,
            )
        except cv2.error as error:
            raise _SolverFailure(f"opencv-p3p: {_first_line(error)}") from None
        if not found or ransac_inliers is None or len(ransac_inliers) < _MINIMAL_SAMPLE:
            inlier_count = 0 if ransac_inliers is None else len(ransac_inliers)
            raise _SolverFailure(f"opencv-p3p: no consensus ({inlier_count} RANSAC inliers)")
        if self.refine:  # keeps the RANSAC pose if OpenCV refuses
            chosen = ransac_inliers.ravel()
            try:
                rvec, tvec = cv2.solvePnPRefineLM(
                    object_points[chosen], image_points[chosen], camera, None, rvec.copy(), tvec.copy()
                )
            except cv2.error:
                pass
        if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
            raise _SolverFailure("opencv-p3p: non-finite pose")
        return cv2.Rodrigues(rvec)[0], tvec.ravel()

    def _solve_poselib(
        self, object_points: np.ndarray, image_points: np.ndarray, camera: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """PoseLib's LO-RANSAC, then its bundle adjustment on the inliers. Returns (R (3, 3), t (3,))."""
        try:
            import poselib
        except ImportError:
            raise _SolverFailure("poselib: not installed (pip install poselib)") from None
        if abs(camera[0, 1]) > 1e-9 or not np.allclose(camera[2], [0.0, 0.0, 1.0]):
            raise _SolverFailure("poselib: intrinsics with skew or a non-[0, 0, 1] last row")
        fx, fy, cx, cy = camera[0, 0], camera[1, 1], camera[0, 2], camera[1, 2]
        # Image size is metadata for PoseLib's absolute pose: it does not enter the estimate.
        model = {"model": "PINHOLE", "width": int(2 * cx), "height": int(2 * cy), "params": [fx, fy, cx, cy]}
        ransac = {
            "max_reproj_error": self.reprojection_error,
            "max_iterations": self.iterations,
            "success_prob": self.confidence,
            "seed": 0 if self.seed is None else int(self.seed),
        }
        bundle = {} if self.refine else {"max_iterations": 0}
        try:
            pose, info = poselib.estimate_absolute_pose(
                np.ascontiguousarray(image_points), np.ascontiguousarray(object_points), model, ransac, bundle
            )
        except Exception as error:  # noqa: BLE001 -- a C++ solver failure of any kind fails the pair
            raise _SolverFailure(f"poselib: {_first_line(error)}") from None
        if int(info.get("num_inliers", 0)) < _MINIMAL_SAMPLE:
            raise _SolverFailure(f"poselib: no consensus ({int(info.get('num_inliers', 0))} RANSAC inliers)")
        return np.asarray(pose.R, dtype=np.float64), np.asarray(pose.t, dtype=np.float64).ravel()


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[-1] if text else type(error).__name__


__all__ = ["SOLVERS", "PnPRansac", "PoseEstimate"]
