"""The statistical limit: the Cramér-Rao bound on X for a pose set, phantom and noise model, from the same
measurement model the joint ML fit uses (model.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapcal.config import NoiseModel
from mapcal.errors import Unobservable

from .model import MeasurementSet, fisher_information
from .observability import inverse_information
from .observations import Observations


@dataclass(frozen=True)
class CramerRaoBound:
    """covariance: (6, 6) lower bound on the covariance of [rotation vector (rad, TCP frame), translation (mm)]
    of any unbiased estimator of X; rotation_rms_deg and translation_rms_mm are the matching RMS errors."""

    covariance: np.ndarray

    @property
    def rotation_rms_deg(self) -> float:
        return float(np.degrees(np.sqrt(np.trace(self.covariance[:3, :3]))))

    @property
    def translation_rms_mm(self) -> float:
        return float(np.sqrt(np.trace(self.covariance[3:, 3:])))


def cramer_rao_bound(obs: Observations, noise: NoiseModel, image_to_tcp: np.ndarray, element_in_base_mm) -> CramerRaoBound:
    """Bound on X for the rows of ``obs`` (which rows are bi-plane, linear or midplane, and their TCP poses;
    the measured values are not used), evaluated at the true ``image_to_tcp`` (mm) and element position.
    The element position is a nuisance parameter: the bound is the X block of the inverse information."""
    info = fisher_information(MeasurementSet.from_observations(obs, noise), image_to_tcp, np.asarray(element_in_base_mm, float))
    cov, deficient = inverse_information(info)
    if deficient:
        raise Unobservable("the pose set leaves X unobservable (singular Fisher information): no finite bound")
    return CramerRaoBound(cov[:6, :6])
