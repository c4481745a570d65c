"""Imitation learning on Hopper-v5 with substitute confounders (de Haan et al. 2019; Wang & Blei 2019).

Modules: :mod:`~deconf.il.envs` (observation wrappers), :mod:`~deconf.il.expert` (the bundled SAC actor),
:mod:`~deconf.il.demonstrations` (Minari datasets), :mod:`~deconf.il.bc` (behavioral cloning),
:mod:`~deconf.il.evaluate`, :mod:`~deconf.il.mask_intervention`, :mod:`~deconf.il.expert_labels`,
:mod:`~deconf.il.dagger`, :mod:`~deconf.il.copycat` (a synthetic causal-confusion env), :mod:`~deconf.il.regimes`
(confusing demonstration regimes), :mod:`~deconf.il.controls` (history and random-projection controls) and
:mod:`~deconf.il.vector_env`. The study (protocol, cells, sweep, report, demo) is :mod:`deconf.il.paper`.
"""
