"""A Keithley 2400-series SourceMeter (2400 or 2425) speaking SCPI over TCP on 127.0.0.1.

Reach it with pyvisa and pyvisa-py as ``TCPIP::127.0.0.1::PORT::SOCKET`` with ``\\n``
terminations. Three modules, one job each: ``server`` (the TCP transport, its sessions and
message timing), ``commands`` (the SCPI command tree: commands to instrument state, the
trigger model, the answers' format) and ``physics`` (what a reading reads and what it
costs). ``docs/simulator.md`` lists the commands, the defaults and the error codes.
"""

from labflow_sim.keithley.physics import KeithleyConfig
from labflow_sim.keithley.server import KeithleySim

__all__ = ["KeithleyConfig", "KeithleySim"]
