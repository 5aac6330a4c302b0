"""The ``qhil`` command line: the entry point (``app``, ``python -m services.cli.app``), the service commands
(``commands``, ``recording_commands``, sharing ``command_common``), the pipeline of ``qhil run``
(``pipeline``), the fault matrix (``fault_matrix``) and a process's first seconds (``early_stop``).

May import everything below it.  This file imports nothing: ``early_stop`` must be importable before
any other module of a service process.
"""
