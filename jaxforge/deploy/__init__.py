"""Deployment over OPC-UA (paper 3.2): the twin as the line's PLC (:mod:`.plc`) and the edge controller
that drives it, or a real line, with trained policies (:mod:`.edge`).  Needs the ``deploy`` extra
(asyncua).  Application layer: uses the twin, the env and trained runs."""
