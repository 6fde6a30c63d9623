"""Identification of the cycle-averaged plant from experiments on the switched rig.

Experiments, their discrete models, fitting, the physics-based averaged model and the whole procedure. Imports
:mod:`pwmctl.rig`, :mod:`pwmctl.valve`, :mod:`pwmctl.params` and :mod:`pwmctl.output` (figures lazily).
"""
