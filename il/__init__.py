"""Imitation learning on Hopper-v5 with substitute confounders (de Haan et al. 2019; Wang & Blei 2019).

Modules: :mod:`~deconf.il.envs` (observation wrappers), :mod:`~deconf.il.expert` (the bundled SAC actor),
:mod:`~deconf.il.demonstrations` (Minari datasets), :mod:`~deconf.il.bc` (behavioral cloning),
:mod:`~deconf.il.evaluate`, :mod:`~deconf.il.mask_intervention`, :mod:`~deconf.il.copycat` (a synthetic
causal-confusion env), :mod:`~deconf.il.experiment` (one cell), :mod:`~deconf.il.sweep` (the tables),
:mod:`~deconf.il.report` and :mod:`~deconf.il.demo` (the main job).
"""
