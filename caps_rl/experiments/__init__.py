"""The benchmark that settles whether CAPS helps: a grid of continual runs, their report.

- ``grid``: cells = (preset, variant, seed), each a continual run plus its final evaluations,
  cached as committed JSON under ``results/<preset>/``.
- ``stats``: 95 % confidence intervals, a bootstrap over seeds and then scenarios.
- ``report``: ``docs/results.md``, its plots and ``results/<preset>/summary.json`` from the cells.
"""
