"""The buses and what every service shares on them: connection strings and their checks (``connections``),
Zenoh security (``zenoh_security``), start-up sync, pacing, lockstep, send retry and health (``common``),
the command-line defaults restated without imports (``defaults``) and the latency trace (``trace``).

May import ``protocols`` and ``hil``; nothing else of ``services`` (every other room imports this one).
"""
