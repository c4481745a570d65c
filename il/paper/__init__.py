"""The study: the paper's experiments (de Haan et al. 2019 with substitute confounders), on any registered task.

:mod:`~deconf.il.paper.protocol` (every setting, as frozen records), :mod:`~deconf.il.paper.cell` (one
configuration trained with one seed), :mod:`~deconf.il.paper.sweep` (the resumable sweep: which cells run,
:mod:`~deconf.il.paper.planning`; where, :mod:`~deconf.il.paper.executors`; its files,
:mod:`~deconf.il.paper.storage`), :mod:`~deconf.il.paper.report` (the report of a results file: its tables,
:mod:`~deconf.il.paper.tables`, and figures, :mod:`~deconf.il.paper.figures`) and :mod:`~deconf.il.paper.demo`
(the main job). The library they use lives one level up, in :mod:`deconf.il`.

>>> from deconf.il.paper.protocol import PROFILES, TABLES, table_cells
>>> sorted(TABLES), sorted(PROFILES)
(['1', '2', '3', '4', '5', '6', '7', '8', '9'], ['demo', 'paper', 'paper-v1', 'smoke'])
>>> rows = table_cells("5")  # Table 5's rows: one CellConfig each, named by its key
>>> rows[0].key, rows[0].deconfounder
('expert', 'expert')
>>> PROFILES["smoke"].task_record.env_id
'Hopper-v5'
"""
