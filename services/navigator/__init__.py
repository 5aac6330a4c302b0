"""The navigator service: the process that reads the IMU on CAN and the cold-atom sensor and altimeter on
Zenoh, and sends solutions on MAVLink and Zenoh (``service``); its input gate (``input_gate``, with the IMU
reorder buffer ``imu_reorder`` and the CAN decoding ``gate_io``), its checkpoints (``checkpoint``) and what
it and the recorder derive from the bus (``derived``).

May import ``protocols``, ``hil`` and ``services.bus``.
"""
