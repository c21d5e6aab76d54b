"""Estimation layer: the bar's state from what the line measures (pyrometers, powers, position, mode),
with the twin as the model.  Imports the twin only; the env, the evaluation and the edge controller use it."""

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

__all__ = ["INVALID", "NO_BAR", "OUTLIER", "STATUS_NAMES", "STUCK", "USED", "Estimator", "EstimatorConfig",
           "EstimatorParams", "EstimatorState", "Measurement", "estimator_params", "gaspari_cohn", "measurement"]
