"""Timing and temperature benchmarks of the device path (run ``python -m benchmarks.pi5``).

:mod:`benchmarks.pi5` times the daemon's own processing path per prediction, runs it
sustained while sampling the board's temperature, and runs the real daemon; beside it,
:mod:`benchmarks.authors_loop` re-implements the published device loop so that both are
timed on the same machine in the same run.  :mod:`benchmarks.floor` sets the device path
against its compute floor; :mod:`benchmarks.measure` holds what the commands share.  Nothing
here is imported by ``edge`` or ``export``.
"""
