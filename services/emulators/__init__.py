"""The emulated sensors: the IMU on CAN, the cold-atom sensor and the altimeter on Zenoh (``sensors``), their
fault injection (``faults``) and a fleet's identities (``fleet``).

May import ``protocols``, ``hil`` and ``services.bus``.
"""
