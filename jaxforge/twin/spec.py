"""The process specification the line is judged by (paper 3.1 and 4.1), in C."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class ProcessSpec:
    """Temperature windows for the pieces at the shear and the limit for every element at any time."""

    desired_low: float = 1060.0
    desired_high: float = 1080.0
    required_low: float = 1010.0
    required_high: float = 1090.0
    max_temperature: float = 1100.0
    target: float = 1070.0
    core_to_surface: float = 100.0
    """K: the through-heating criterion, the most the core may lie below (or above) the surface at the shear
    (docs/physics.md "Surface and core"); a lumped (1-D) twin has core = surface and always meets it."""

    def through_heated(self, exit_surface, exit_core) -> dict:
        """Fraction of the (finite) pieces whose core is within ``core_to_surface`` K of their surface at the
        shear, and the largest difference."""
        s = np.asarray(exit_surface, dtype=np.float64).reshape(-1)
        c = np.asarray(exit_core, dtype=np.float64).reshape(-1)
        ok = np.isfinite(s) & np.isfinite(c)
        if not np.any(ok):
            return {"through_heated": float("nan"), "core_to_surface_max": float("nan")}
        d = np.abs(s[ok] - c[ok])
        return {"through_heated": float(np.mean(d <= self.core_to_surface)), "core_to_surface_max": float(np.max(d))}

    def fractions(self, exit_temperatures) -> dict:
        """Fractions of the (finite) pieces inside the desired and required windows."""
        t = np.asarray(exit_temperatures, dtype=np.float64).reshape(-1)
        t = t[np.isfinite(t)]
        if t.size == 0:
            return {"desired": float("nan"), "required": float("nan")}
        return {
            "desired": float(np.mean((t >= self.desired_low) & (t <= self.desired_high))),
            "required": float(np.mean((t >= self.required_low) & (t <= self.required_high))),
        }


SPEC = ProcessSpec()
