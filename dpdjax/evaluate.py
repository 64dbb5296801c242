"""``python -m dpdjax.evaluate --run RUN_DIR --out DIR [--map FILE] [--episodes N] [--step K]``:
roll a trained policy out greedily on a user's map (``--map``, :mod:`dpdjax.maps`) or on the
run's held-out maps, beside the oracle and the baselines; writes DIR/evaluation.json and
DIR/evaluation.png (:func:`dpdjax.evaluation.evaluate_run_dir`). The same as ``dpdjax evaluate``."""

if __name__ == "__main__":
    import sys

    from dpdjax.cli import evaluate_main
    sys.exit(evaluate_main())
