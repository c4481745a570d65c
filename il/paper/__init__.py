"""The study: the paper's experiments on Hopper-v5 (de Haan et al. 2019 with substitute confounders).

:mod:`~deconf.il.paper.protocol` (every setting, as frozen records), :mod:`~deconf.il.paper.cell` (one
configuration trained with one seed), :mod:`~deconf.il.paper.sweep` (resumable executors and persistence),
:mod:`~deconf.il.paper.report` (tables and figures from a results file) and :mod:`~deconf.il.paper.demo`
(the main job). The library they use lives one level up, in :mod:`deconf.il`.
"""
