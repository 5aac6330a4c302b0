"""Recordings: the recorder service (``recorder``), the MCAP file and its reader (``store``, with the copy of
records ``mcap_records`` and the compiled scans ``mcap_scan`` and ``can_scan``), the navigator's inputs
rebuilt from a recording (``recorded_inputs``), replay, check and the CAN and MAVLink exports
(``replayer``) and the ROS bags (``ros_export``).

May import ``protocols``, ``hil``, ``services.bus``, ``services.navigator`` (the gate a replay rebuilds
the inputs with) and ``services.emulators`` (a fleet's identities).
"""
