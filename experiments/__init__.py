"""The paper-figure experiments, one module per figure or table, each run from the repository root:

    python -m experiments.fig5_learning_curves --preset {quick,paper} --out DIR [--runs runs] [--seeds ...]
    python -m experiments.fig6_episode         --preset {quick,paper} --out DIR [--runs runs] [--seed 0]
    python -m experiments.fig7_geometry        --preset {quick,paper} --out DIR [--runs runs] [--seed 0]
    python -m experiments.compare_methods      --preset {quick,paper} --out DIR [--runs runs] [--seeds ...]
    python -m experiments.gap_sharing          --out DIR RUN_DIR [RUN_DIR ...]
    python -m experiments.dpd_vs_two_step      --preset {quick,paper} --out DIR
    python -m experiments.system_geometries    --out DIR

Shared pieces, one concept a module:

* :mod:`experiments.presets`: what an experiment preset fixes (the training preset it names in
  :data:`dpdjax.config.PRESETS`, seeds, baseline budgets, evaluation sizes).
* :mod:`experiments.runs`: the trained agents (variants ``comm``, ``naive``, ``comm_noib``) as
  :class:`~experiments.runs.TrainedRun` records: the quick preset's vmapped, cached training,
  or the paper preset's run directories (trained with :func:`dpdjax.training_run.train_run`).
* :mod:`experiments.rollouts`: a trained run's greedy and random episodes on given worlds, and
  the agents' values along them.
* :mod:`experiments.stats`: the summary statistics the tables report.
* :mod:`experiments.cli`: the shared command line, output directories and provenance.

Everything else comes from the library: held-out maps (:mod:`dpdjax.evaluation`), the geometry
baselines (:mod:`dpdjax.baselines.suite`), compile-and-time (:mod:`dpdjax.timing`), JSON and run
directories (:mod:`dpdjax.runio`) and figures (:mod:`dpdjax.plotting`).
"""
