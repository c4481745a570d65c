"""Imitation learning on MuJoCo robots with substitute confounders (de Haan et al. 2019; Wang & Blei 2019).

Modules: :mod:`~deconf.il.envs` (observation wrappers), :mod:`~deconf.il.expert` (the bundled SAC actor),
:mod:`~deconf.il.demonstrations` (Minari datasets), :mod:`~deconf.il.bc` (behavioral cloning),
:mod:`~deconf.il.evaluate`, :mod:`~deconf.il.mask_intervention`, :mod:`~deconf.il.expert_labels`,
:mod:`~deconf.il.dagger`, :mod:`~deconf.il.copycat` (a synthetic causal-confusion env), :mod:`~deconf.il.regimes`
(confusing demonstration regimes), :mod:`~deconf.il.controls` (history and random-projection controls) and
:mod:`~deconf.il.vector_env`; :mod:`~deconf.il.tasks` names the robots. The study (protocol, cells, sweep,
report, demo) is :mod:`deconf.il.paper`.

The whole loop on the copycat environment (no MuJoCo), with the true state hidden and the previous action in
the input: demonstrations, BC, evaluation.

>>> import tempfile
>>> from deconf.il.bc import train_bc
>>> from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
>>> from deconf.il.demonstrations import generate_demonstrations
>>> from deconf.il.envs import make_env
>>> from deconf.il.evaluate import evaluate
>>> with tempfile.TemporaryDirectory() as root:  # a Minari dataset, here in a folder of its own
...     demos = generate_demonstrations(CopycatExpert(), 4, seed=0, env_id=ENV_ID, root=root,
...                                     dataset_id="doc/copycat-v0", progress=False)
>>> demos.n_episodes, demos.observations.shape
(4, (800, 2))
>>> inputs = demos.inputs(LEAK_DROP_DIMS, prev_action=True)  # [o_t, a_{t-1}]
>>> policy = train_bc(inputs, demos.actions, epochs=2, seed=0, progress=False)
>>> result = evaluate(policy, lambda: make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS, prev_action=True), 2, seed=100)
>>> result.returns.shape, result.ci_low <= result.mean <= result.ci_high
((2,), True)
"""
