"""Defaults of the service commands' options, in a module that imports nothing heavy, so that the
command line builds its parsers (``qhil COMMAND --help``) without numpy, numba or pymavlink.

Each value is also the default of what it configures, which imports it from here: one truth.
"""
from __future__ import annotations

TOL_POSITION_M = 1e-4
"""``qhil replay --check``: the largest position difference (m) against the recorded solutions that passes."""
TOL_VELOCITY_MPS = 1e-6
"""``qhil replay --check``: the largest velocity difference (m/s) that passes."""
TOL_ATTITUDE_RAD = 1e-8
"""``qhil replay --check``: the largest attitude difference (rad, the angle between the quaternions) that passes."""
CHECKPOINT_PERIOD_S = 1.0
"""Wall seconds between two checkpoints of the navigator service (``--checkpoint-period``)."""
MAVLINK_SYSTEM_ID = 1
"""The navigator's MAVLink system id (``--system-id``); :data:`protocols.mavlink_mapping.DEFAULT_SYSTEM_ID`,
restated here because the mapping imports pymavlink (tests/test_cli.py holds them equal)."""
IMU_BASE_ID = 0x100
"""The IMU's base CAN identifier (``--base-id``); :data:`protocols.imu_can.DEFAULT_BASE_ID`, restated as above
(the protocol module imports numpy)."""
MAVLINK_COMPONENT_ID = 191
"""The navigator's MAVLink component id, MAV_COMP_ID_ONBOARD_COMPUTER (``--component-id``);
:data:`protocols.mavlink_mapping.DEFAULT_COMPONENT_ID`, restated as above."""
MAVLINK_CLOCKS = ("flight", "source", "log")
"""The clocks ``qhil export-mavlink --clock`` stamps a tlog with, the default first
(:func:`services.recording.replayer.export_mavlink`)."""
ROS_FORMATS = ("ros2", "ros1")
"""``qhil export-ros2 --format``, the default first: rosbag2 with MCAP storage (a directory), or a ROS 1 bag (a file)."""
ROS_CLOCKS = ("source", "flight")
"""``qhil export-ros2 --clock``, the default first: scenario time, or scenario time plus the run's epoch
(:mod:`services.recording.ros_export`)."""
