"""Screen of the schedules ``TrainConfig.lr_decay_start`` and ``TrainConfig.ent_decay_start``
(and Polyak averaging on top) for ``paper_fast``, paired within each seed: one run trains the
shared first ``--branch`` updates (no decay has started, so they are the constant preset's bit
for bit, tested in ``tests/test_train.py``), then branches into the preset as it is
("constant"), the learning rate decaying from ``--start`` ("decay"), the entropy bonus decaying
from ``--start`` ("ent_decay") and both ("both"), each to the preset's last update. Every branch
keeps the host-side average avg <- rho avg + (1 - rho) params from the initial parameters (the
recursion of ``TrainConfig.param_average``). From ``--from`` on, every ``--eval-every`` updates,
the parameters and their average are evaluated greedily on the 256 fixed starts
(:func:`dpdjax.evaluation.evaluate`: the mean final bound, m, and for the parameters the
fraction of episodes ending with two stations closer than ``CLUMP_M``, i.e. sharing a gap).

    python -m benchmarks.lr_decay_screen --seeds 0 1 2 3 --out benchmarks/time_to_quality/lr_decay_screen.json
    python -m benchmarks.lr_decay_screen --seeds 0 1 --branches constant ent_decay both --out OUT.json

Quality only (no timing): it can run beside other jobs.
"""

from __future__ import annotations

import dataclasses
import datetime
import sys

import jax
import numpy as np
import optax

from dpdjax.cliutil import OneLineParser, ranged, run_command
from dpdjax.config import PRESETS
from dpdjax.evaluation import clumped, evaluate
from dpdjax.runio import atomic_write_json
from dpdjax.train import init_runner, make_chunk, make_components


BRANCHES = ("constant", "decay", "ent_decay", "both")


def greedy_bound(config, params) -> tuple[float, float]:
    """The greedy policy's mean final bound (m) and fraction of episodes sharing a gap."""
    greedy, _ = evaluate(config, params)
    sharing = clumped(np.asarray(greedy.stations[-1]))
    return float(np.asarray(greedy.bounds[-1]).mean()), float(sharing.mean())


def screen_seed(seed: int, start: float, rho: float, branch: int, first_eval: int, every: int,
                branches=("constant", "decay"), log=print):
    base, hp = PRESETS["paper_fast"].config, PRESETS["paper_fast"].hparams
    configs = dict(constant=base, decay=dataclasses.replace(base, lr_decay_start=start),
                   ent_decay=dataclasses.replace(base, ent_decay_start=start),
                   both=dataclasses.replace(base, lr_decay_start=start, ent_decay_start=start))
    runner = init_runner(make_components(base), jax.random.PRNGKey(seed), hp)
    one = {name: make_chunk(configs[name], 1) for name in branches}
    avg = runner.params
    for _ in range(branch):  # shared trunk: the decay starts at start * n_updates >= branch
        runner, _ = one[branches[0]](runner, hp)
        avg = optax.incremental_update(runner.params, avg, 1.0 - rho)
    out = {}
    for name, chunk in one.items():
        r, a, points = runner, avg, []
        for u in range(branch + 1, base.n_updates + 1):
            r, _ = chunk(r, hp)
            a = optax.incremental_update(r.params, a, 1.0 - rho)
            if u >= first_eval and (u - first_eval) % every == 0:
                (raw, clumped), (ema, _) = greedy_bound(base, r.params), greedy_bound(base, a)
                p = dict(update=u, raw=raw, ema=ema, raw_clumped=clumped)
                points.append(p)
                log(f"seed {seed} {name:9s} update {u}: raw {raw:.4f} ema {ema:.4f} sharing {clumped:.3f}")
        out[name] = points
    return out


def main(argv=None) -> int:
    p = OneLineParser(prog="python -m benchmarks.lr_decay_screen", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=ranged(int, 0), nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--start", type=ranged(float, 0.0, 1.0), default=0.5, help="lr_decay_start of the decay branch")
    p.add_argument("--rho", type=ranged(float, 0.0, 0.999), default=0.9, help="the average's decay")
    p.add_argument("--branch", type=ranged(int, 1), default=200, help="updates of the shared trunk")
    p.add_argument("--from", dest="first_eval", type=ranged(int, 1), default=250)
    p.add_argument("--eval-every", type=ranged(int, 1), default=10)
    p.add_argument("--branches", nargs="+", choices=BRANCHES, default=["constant", "decay"],
                   help="the branches to train after the trunk")
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    if a.branch > a.start * PRESETS["paper_fast"].config.n_updates:
        p.error(f"--branch: must be <= start * n_updates = {a.start * PRESETS['paper_fast'].config.n_updates:g}")
    result = dict(description=(f"paper_fast, seeds {a.seeds}: shared trunk of {a.branch} updates, then the "
                               f"branches {a.branches} (decays from {a.start} of the updates); host average rho={a.rho}; "
                               f"greedy final bound (m) on the 256 fixed starts from update {a.first_eval} "
                               f"every {a.eval_every}"),
                  date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  start=a.start, rho=a.rho, branch=a.branch, seeds={})
    for seed in a.seeds:
        result["seeds"][str(seed)] = screen_seed(seed, a.start, a.rho, a.branch, a.first_eval, a.eval_every,
                                                 tuple(a.branches))
        atomic_write_json(a.out, result)  # after every seed: a killed screen keeps what it did
    return 0


if __name__ == "__main__":
    sys.exit(run_command(main))
