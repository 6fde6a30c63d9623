"""The thesis valve (Omara 1992, Chapters 2-3): porting area, Eq. 3.22 and its integrator, cycles, maps, studies.

Imports nothing of pwmctl but :mod:`pwmctl.params` and :mod:`pwmctl.output` (figures lazily, from result objects).
"""
