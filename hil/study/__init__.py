"""The study application on the navigation core: the Monte Carlo runner (``montecarlo``), sweeps local or on
Dask (``sweep``, ``sweep_run``, ``sweep_report``, ``sweep_cli``), the paper's report (``report``), the
benchmarks (``benchmark``) and the core's commands (``cli``).

May import ``protocols`` and the core, ``hil``; the core imports nothing of it.
"""
