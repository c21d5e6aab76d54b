"""Estimation layer: the bar's state from what the line measures (pyrometers, powers, position, mode),
with the twin as the model, and the line's drift from its twin (:mod:`jaxforge.estimate.drift`: CUSUM tests
on the estimator's innovations and zone gains).  Imports the twin only; the env, the evaluation and the edge
controller use it."""

from jaxforge.estimate.drift import (  # binds the module too: jaxforge.estimate.drift
    DriftConfig,
    DriftState,
    DriftThresholds,
    Innovation,
    drift_thresholds,
    thresholds_from_record,
    update_with_innovation,
)
from jaxforge.estimate.enkf import (
    INVALID,
    NO_BAR,
    OUTLIER,
    STATUS_NAMES,
    STUCK,
    USED,
    Estimator,
    EstimatorConfig,
    EstimatorParams,
    EstimatorState,
    Measurement,
    estimator_params,
    gaspari_cohn,
    measurement,
)

__all__ = ["INVALID", "NO_BAR", "OUTLIER", "STATUS_NAMES", "STUCK", "USED", "DriftConfig", "DriftState",
           "DriftThresholds", "Estimator", "EstimatorConfig", "EstimatorParams", "EstimatorState", "Innovation",
           "Measurement", "drift", "drift_thresholds", "estimator_params", "gaspari_cohn", "measurement",
           "thresholds_from_record", "update_with_innovation"]
