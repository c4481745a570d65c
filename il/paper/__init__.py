"""The study: the paper's experiments (de Haan et al. 2019 with substitute confounders), on any registered task.

:mod:`~deconf.il.paper.protocol` (every setting, as frozen records), :mod:`~deconf.il.paper.cell` (one
configuration trained with one seed), :mod:`~deconf.il.paper.sweep` (resumable executors and persistence),
:mod:`~deconf.il.paper.report` (tables and figures from a results file) and :mod:`~deconf.il.paper.demo`
(the main job). The library they use lives one level up, in :mod:`deconf.il`.

>>> from deconf.il.paper.protocol import PROFILES, TABLES, table_cells
>>> sorted(TABLES), sorted(PROFILES)
(['1', '2', '3', '4', '5'], ['demo', 'paper', 'paper-v1', 'smoke'])
>>> rows = table_cells("5")  # Table 5's rows: one CellConfig each, named by its key
>>> rows[0].key, rows[0].deconfounder
('expert', 'expert')
>>> PROFILES["smoke"].task_record.env_id
'Hopper-v5'
"""
