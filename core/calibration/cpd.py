"""Rigid coherent point drift (Myronenko & Song 2010), P-III's position-only baseline.

The same EM as the hybrid mixture model (:mod:`core.calibration.hmm`, P-III eq. 5–16) with
the von Mises–Fisher part removed: a Gaussian mixture on the robot's TCP positions, a
uniform outlier term of weight w, ``H = Y′PX′ᵀ`` (eq. 12 without H2).  Two departures from
the original CPD, both so that the answer does not depend on the length unit: the outlier
term is the uniform density over the bounding box of the sensor points (CPD's
``(2πσ²)^{3/2}·w/(1−w)·M/N`` constant mixes a density with a count), and EM stops on the
change of the negative log-likelihood per point.  Coarse frame alignment, eq. 17 and the
mount rotation (eq. 18 on SO(3)) are those of the HMM, as P-III compared them.
"""

from __future__ import annotations

import numpy as np

from core.calibration.alignment import ProgressCallback
from core.calibration.hmm import calibrate_mixture
from core.calibration.trajectory import CalibrationResult, PoseTrajectory


def calibrate_cpd(
    robot: PoseTrajectory,
    sensor: PoseTrajectory,
    *,
    correspondence: bool = False,
    outlier_weight: float = 0.1,
    max_iterations: int = 100,
    tol: float = 1e-6,
    max_points: int = 1000,
    progress: ProgressCallback | None = None,
    T_tcp_sensor_guess: np.ndarray | None = None,
) -> CalibrationResult:
    """T_base_world by rigid CPD on positions; T_tcp_sensor the mount rotation (zero lever arm).

    Arguments as :func:`core.calibration.hmm.calibrate_hmm` (``correspondence`` restricts the
    posterior to poses close in time; rigid CPD proper is ``correspondence=False``).
    """
    return calibrate_mixture(
        robot,
        sensor,
        oriented=False,
        correspondence=correspondence,
        outlier_weight=outlier_weight,
        max_iterations=max_iterations,
        tol=tol,
        max_points=max_points,
        progress=progress,
        method="cpd",
        T_tcp_sensor_guess=T_tcp_sensor_guess,
    )
