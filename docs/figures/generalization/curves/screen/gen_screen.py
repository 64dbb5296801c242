"""Screen: a generalist variant trained and scored on the experiment's 256 held-out maps.

The script that produced general_fast_s{0,1}.json here (run from the repository root with
PYTHONPATH=.; outputs under runs/). experiments/generalist_curves.py is its committed form
(it takes the oracle from the suite instead of the committed table and trains in chunks of
gcd(every, 10)); at update 100 of seed 0 the two agree to 2.5e-6 of the mean ratio.
The general_terminal_bonus_s*.json files came from an earlier revision that scored the
parameters only, every 50 updates, and whose train_s does not count the training (not
synchronised).

python gen_screen.py SEED PRESET "config overrides" "hparam overrides" [EVAL_EVERY]
Ratios use the committed oracle bounds per map (docs/figures/generalization/generalization.json,
same maps: heldout_worlds(256, key chain 777), same starts and noise: PRNGKey(eval_seed)).
"""
import sys, time, json, pickle, dataclasses
import jax, numpy as np
from dpdjax.config import PRESETS
from dpdjax.evaluation import evaluate
from dpdjax.train import init_runner, make_chunk, make_components

seed, pname = int(sys.argv[1]), sys.argv[2]
over = eval("dict(" + sys.argv[3] + ")"); hpo = eval("dict(" + sys.argv[4] + ")")
every = int(sys.argv[5]) if len(sys.argv) > 5 else 50
p = PRESETS[pname]
config = dataclasses.replace(p.config, eval_episodes=256, **over)
hp = p.hparams.replace(**hpo)
tag = pname + "_" + "_".join(f"{k}{v}" for k, v in {**over, **hpo}.items()) + f"_s{seed}"
ref = json.load(open("docs/figures/generalization/generalization.json"))
oracle = np.asarray(ref["oracle_bound_m"]); ss = np.asarray(ref["methods"]["sense and search"]["ratios"])
runner = init_runner(make_components(config), jax.random.PRNGKey(seed), hp)
chunk = make_chunk(config, 10).lower(runner, hp).compile()
t0 = time.time(); pts = []
for done in range(10, config.n_updates + 1, 10):
    runner, m = chunk(runner, hp)
    if done % every == 0 or done == config.n_updates:
        jax.block_until_ready(runner)
        tr = time.time() - t0
        pt = dict(update=done, train_s=tr, train_bound=float(np.asarray(m["final_bound"]).mean()))
        for name, params in (("raw", runner.params), ("avg", runner.average)):
            if params is None:
                continue
            g, _ = evaluate(config, params)
            fb = np.asarray(g.bounds[-1], np.float64); r = fb / oracle
            pt[name] = dict(ratio_mean=float(r.mean()), ratio_se=float(r.std(ddof=1) / 16),
                            ratio_median=float(np.median(r)), minus_ss=float((r - ss).mean()),
                            minus_ss_se=float((r - ss).std(ddof=1) / 16),
                            low_snr=float(np.asarray(g.in_low_snr[-1]).mean()))
            pt[name + "_ratios"] = r.tolist()
        pts.append(pt)
        print(tag, done, f"{tr:.0f}s", {k: v for k, v in pt.items() if k in ("raw", "avg", "train_bound")}, flush=True)
        json.dump(dict(tag=tag, points=pts), open(f"runs/{tag}.json", "w"))
        t0 = time.time() - tr  # evaluation excluded from the training clock
pickle.dump(jax.device_get(runner.policy), open(f"runs/{tag}.pkl", "wb"))
