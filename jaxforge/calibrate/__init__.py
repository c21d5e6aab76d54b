"""Calibration layer: the twin fitted to what the line logged (docs/digital-twin.md).

``replay`` runs the logged power and movement history through the twin; ``fit`` fits chosen physical
parameters to the logged pyrometer readings and exit temperatures by gradient, with their uncertainty;
``synthetic`` writes logs of a simulated plant with a known answer.  Imports the twin only.
"""

from jaxforge.calibrate.fit import (ALIASES, BOUNDS, Calibration, CalibrationConfig, Calibrator, FitParameter,
                                    exit_errors, parse_fit, pyrometer_errors, rms)
from jaxforge.calibrate.replay import Prediction, Replays, entry_basis, entry_profile, replay, replays_from_logs
from jaxforge.calibrate.synthetic import PlantRun, simulate_bars, write_log

__all__ = ["ALIASES", "BOUNDS", "Calibration", "CalibrationConfig", "Calibrator", "FitParameter", "PlantRun",
           "Prediction", "Replays", "entry_basis", "entry_profile", "exit_errors", "parse_fit", "pyrometer_errors", "replay",
           "replays_from_logs", "rms", "simulate_bars", "write_log"]
