"""The live view: the Zenoh key space served to Foxglove over its WebSocket protocol (``foxglove_view``), and
the layout it ships (``foxglove-layout.json``).

May import ``protocols``, ``hil``, ``services.bus``, ``services.navigator`` (the derived channels) and
``services.recording``.
"""
