"""Control layer: controllers that decide the controlled zones' powers by optimising through the twin
(:mod:`jaxforge.control.mpc`, receding-horizon control).  Beside the agents: it knows the env and the twin,
never the evaluation or an application, so the evaluation and the edge controller both use it."""

from jaxforge.control.mpc import MeasuredBar, MeasuredLine, MpcConfig, Planner, ShiftPlanner

__all__ = ["MeasuredBar", "MeasuredLine", "MpcConfig", "Planner", "ShiftPlanner"]
