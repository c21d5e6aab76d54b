"""Twin layer: the heating line as a pure ``lax.scan`` step over bar state, with its parameters."""

from jaxforge.twin.config import (
    MW,
    PAPER_HOLD_DURATION,
    PAPER_HOLD_TURNS,
    LineConfig,
    LineParams,
    default_params,
    validate_params,
    zone_layout,
)
from jaxforge.twin.line import (
    MODE_NAMES,
    NORMAL,
    STOPPED,
    WARM_HOLD,
    EnergyAccount,
    HeatingLine,
    LineState,
    StepRecord,
    constant_schedule,
    sanitize_zone_powers,
    warm_hold_travel,
)

__all__ = [
    "MW",
    "MODE_NAMES",
    "NORMAL",
    "PAPER_HOLD_DURATION",
    "PAPER_HOLD_TURNS",
    "STOPPED",
    "WARM_HOLD",
    "EnergyAccount",
    "HeatingLine",
    "LineConfig",
    "LineParams",
    "LineState",
    "StepRecord",
    "constant_schedule",
    "default_params",
    "sanitize_zone_powers",
    "validate_params",
    "warm_hold_travel",
    "zone_layout",
]
