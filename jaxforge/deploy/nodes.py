"""The OPC-UA address space of the line, shared by the twin's server and the edge controller.

Everything lives under ``Objects/HeatingLine`` in the namespace :data:`NAMESPACE_URI`.  Values are in
the units the line's HMI shows: temperatures in C, positions in m, powers in W, times in s.

=========================  ======================  =====  =================================================
Name                       Type                    R/W    Meaning
=========================  ======================  =====  =================================================
Cycle                      Int64                   R      control cycle counter (one per control period)
ControlPeriod              Double                  R      s of line time per cycle (5 s)
Speedup                    Double                  R      line time / wall time (1 on a real line)
SimTime                    Double                  R      s since the server started the line (the line
                                                          time at the end of the last period)
BarNumber                  Int64                   R      bar now in the oven (0, 1, ...); in continuous
                                                          production the front bar, the next to be cut (the
                                                          positions, PiecesCut and BarTime are its)
BarTime                    Double                  R      s since this bar entered the line
Mode                       String                  R      "normal", "warm hold" or "stopped"
HoldTime                   Double                  R      s into the current warm hold (0 outside one)
HeadPosition, TailPosition Double                  R      m from the line entry
ShiftTime                  Double                  R      continuous production only: s into the current shift
                                                          (shifts of the line file's ``[production] shift_s``
                                                          back to back from the PLC's start)
RunTime                    Double                  R      continuous production only: s since the line last
                                                          started after a stop (0 in a stop; HoldTime is the
                                                          time into it)
PyrometerTemperature       Double[n_pyrometers]    R      C, the line file's pyrometers (ambient if no bar)
PyrometerBarPresent        Boolean[n_pyrometers]   R      a bar is under the pyrometer
SegmentTemperature         Double[n_segments]      R      C, the twin's own segment temperatures (soft sensor:
                                                          only with ``serve-twin --soft-sensor``; a real line
                                                          has no such node)
SegmentOnLine              Boolean[n_segments]     R      segment not yet sheared (soft sensor, as above)
ZonePowerSetpoint<k>       Double                  R/W    W, in [0, P_max], one per controlled zone k (1-based
                                                          zone number; 3, 4, 5 on the default line); bad
                                                          writes are rejected
ZonePower                  Double[n_zones]         R      W, power applied per zone (fixed zones included)
PieceExitTemperature       Double[n_segments]      R      C, exit temperature of each piece of the last
                                                          finished bar (NaN before the first)
PiecesCut                  Int64                   R      pieces of the current bar past the shear
RecentBars                 Int64[16]               R      the last bars that left the line, oldest first (-1:
                                                          none yet); with ``serve-twin --retain`` they survive
                                                          a restart of the PLC
RecentBarExitTemperature   Double[16 * n_segments] R      C, their pieces: bar i of RecentBars at
                                                          ``i * n_segments ...``, ordered as
                                                          PieceExitTemperature (NaN: none); written with
                                                          RecentBars in one step (one read of both is one
                                                          snapshot, same SourceTimestamp)
AlarmOverTemperature       Boolean                 R      an element of the current bar is above the limit
AlarmWatchdog              Boolean                 R      no setpoint written for ``watchdog`` s: the PLC
                                                          runs the recipe powers
AlarmText                  String                  R      the active alarms, human readable (with a drift
                                                          alarm: the drifting zones and "recalibrate the twin
                                                          (python -m jaxforge.calibrate)")
ControllerStatus           String                  R/W    written by the edge controller with its setpoints:
                                                          "ok", or the pyrometers its estimator rejected
PyrometerFlags             Int64[n_pyrometers]     R/W    written by the edge controller: 0 used, 1 no bar,
                                                          2 invalid (NaN, inf, implausible), 3 stuck,
                                                          4 outlier (``jaxforge.estimate``)
AlarmDrift                 Boolean                 R/W    written by the edge controller: its drift detector
                                                          (``jaxforge.estimate.drift``) finds the line off its
                                                          twin; latched until the controller restarts after a
                                                          recalibration
DriftText                  String                  R/W    written by the edge controller: the drifting zones
                                                          and direction ("zone 2 heats less than the twin
                                                          (statistic 1.05)"), "" without drift
ControllerId               String                  R/W    the lease: the id of the controller that holds the
                                                          line ("" none); a controller takes a free or lapsed
                                                          lease by writing its id, "" releases it
ControllerHeartbeat        Int64                   R/W    the lease holder's heartbeat, rising by one per
                                                          write; the PLC's watchdog counts only these
RecipePower<k>             Double                  R/W    W, the recipe the PLC runs when its watchdog trips
                                                          (an engineer's parameter)
AlarmIntruder              Boolean                 R/W    a write, request, login or certificate was refused
                                                          (latched; an engineer resets it by writing False)
IntruderCount              Int64                   R      how many were refused since the PLC started
=========================  ======================  =====  =================================================

Who may write what (``jaxforge.deploy.security.ROLES``): an operator nothing; a controller the setpoints,
its status nodes and the lease, the setpoints and status only from the session that holds the lease; an
engineer also ``RecipePower<k>``, ``AlarmIntruder`` and the release of another's lease.  Node ids are
strings, ``HeatingLine.<name>``; measurements and setpoints are AnalogItemType with EURange and
EngineeringUnits.

Why the drift alarm is the controller's and not the PLC's: only the controller has the twin (its
estimator) that the line is compared with.  It is a Boolean of its own beside a text, as the PLC's other
alarms are, so that an HMI raises it like any alarm; ``ControllerStatus`` keeps saying what happened to
this cycle's readings.  The PLC folds it into ``AlarmText``.
"""

from __future__ import annotations

NAMESPACE_URI = "urn:jaxforge:forging-line"
OBJECT = "HeatingLine"
DEFAULT_ENDPOINT = "opc.tcp://127.0.0.1:4840/jaxforge/"



class SetupError(RuntimeError):
    """The server is not the line the controller was set up for (missing nodes): not retried."""


def setpoint_names(controlled_zones) -> tuple:
    """The setpoint nodes of a line's controlled zones (0-based indices): ``ZonePowerSetpoint<k>``, k 1-based."""
    return tuple(f"ZonePowerSetpoint{z + 1}" for z in controlled_zones)


#: The setpoints of the default line (zones 3, 4, 5).
SETPOINTS = setpoint_names((2, 3, 4))

MODE_NAMES = {0: "normal", 1: "warm hold", 2: "stopped"}  # the twin's NORMAL, WARM_HOLD, STOPPED

#: What the controller reads every cycle, in one call: what a real line measures (``SimTime``: the line's
#: time, the line log's ``time_s``).
MEASUREMENTS = ("Cycle", "SimTime", "BarNumber", "BarTime", "Mode", "HoldTime", "HeadPosition", "TailPosition",
                "PyrometerTemperature", "PyrometerBarPresent", "ZonePower", "PiecesCut",
                "PieceExitTemperature", "AlarmOverTemperature", "AlarmWatchdog")
#: The line's state in continuous production (``serve-twin --mode production``), read by a production policy.
LINE_STATE = ("ShiftTime", "RunTime")
#: The twin's soft sensor (``serve-twin --soft-sensor``), read only by ``control --soft-sensor``.
SOFT_SENSOR = ("SegmentTemperature", "SegmentOnLine")
#: What the controller writes beside the setpoints (nothing in shadow mode); a line may offer none of them.
CONTROLLER_STATUS = ("ControllerStatus", "PyrometerFlags", "AlarmDrift", "DriftText")
#: The PLC's last finished bars (optional: a line may not offer them; then PieceExitTemperature is used).
HISTORY = ("RecentBars", "RecentBarExitTemperature")
#: The lease: the controller that holds the line writes its id and a heartbeat (+1) with every setpoint write.
LEASE = ("ControllerId", "ControllerHeartbeat")
