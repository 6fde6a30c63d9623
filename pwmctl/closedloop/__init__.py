"""The closed loop: scenario files, the loop against the full switched plant, the runner, metrics and sweeps.

Imports :mod:`pwmctl.identify`, :mod:`pwmctl.rig`, :mod:`pwmctl.valve`, :mod:`controllers` and the top-level
:mod:`pwmctl.params` and :mod:`pwmctl.output`; reports only lazily, from result objects.
"""
