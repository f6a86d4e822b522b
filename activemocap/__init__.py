"""activemocap: active human motion capture with a PX4 drone.

The command-line entry point lives here; the work is done in the role packages
``service`` (fusion, planning, daemon), ``flightmodel``, ``sim_bridge`` and
``perception``.
"""

__version__ = "0.1.0"
