"""Reports of validation campaigns: tables, plots, HTML, and the words of the answers (Q1 / Q2).

- :mod:`~wamival.report.html`: the HTML report (tables, plots, CSV files beside it);
- :mod:`~wamival.report.plots`: its plots; :mod:`~wamival.report.answers`: the Q1 / Q2 sentences and
  the labels of attack settings; :mod:`~wamival.report.compare`: systems under test side by side;
- :mod:`~wamival.report.commands`: ``wamival report``.

Example: an attack setting (strategy, norm, attack budget) as the report labels it:

>>> from wamival.report.answers import setting_label
>>> setting_label(("miss", "linf", 0.1))
'miss linf budget 0.1'
"""
