"""The full rig around the valve: compiled kernel, its Python side, the Radau reference, the sensors.

The kernel integrates the full plant; its Python side holds inputs over intervals, runs, finds periodic states and
studies the accumulator. Imports :mod:`pwmctl.valve`, :mod:`pwmctl.params` and :mod:`pwmctl.output` (figures lazily,
from result objects).
"""
