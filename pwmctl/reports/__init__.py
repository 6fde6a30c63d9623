"""Figures and reports: matplotlib figures, the self-contained HTML writer, the linear, scenario and sweep reports.

The highest wing below the command line: it may import every other wing. The other wings reach it only through
lazy imports on their result objects (``.plot()``, ``write(...)``).
"""
