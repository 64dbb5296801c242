"""dpdjax's XLA:CPU option (dpdjax.xla_options): when it is set, when the user's choice stands,
and that a process which imports dpdjax compiles its reductions without YNNPACK fusions."""

import json
import os
import subprocess
import sys

import pytest

from dpdjax import xla_options
from benchmarks.xla_options import HIGHER_IS_BETTER, summarise

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_apply_appends_the_option_once_and_respects_the_users_choice():
    env = {"XLA_FLAGS": "--xla_backend_optimization_level=0"}
    assert xla_options.apply(env) == "set"
    assert env["XLA_FLAGS"].split() == ["--xla_backend_optimization_level=0", xla_options.OPTION]
    assert xla_options.apply(env) == "user"  # a second import changes nothing
    assert env["XLA_FLAGS"].count(xla_options.FLAG) == 1
    empty = {}
    assert xla_options.apply(empty) == "set" and empty["XLA_FLAGS"] == xla_options.OPTION
    own = {"XLA_FLAGS": f"{xla_options.FLAG}=reduce"}
    assert xla_options.apply(own) == "user" and own["XLA_FLAGS"] == f"{xla_options.FLAG}=reduce"
    keep = {xla_options.KEEP_ENV: "1"}
    assert xla_options.apply(keep) == "kept" and "XLA_FLAGS" not in keep


PROBE = """
import json, os, jax, jax.numpy as jnp
import dpdjax
from dpdjax.xla_options import in_effect
f = jax.jit(lambda x: jnp.sum(jnp.exp(x) * 2.0, axis=0))
text = f.lower(jnp.ones((8, 4096))).compile().as_text()
print(json.dumps(dict(ynn="ynn" in text, in_effect=in_effect(), flags=os.environ.get("XLA_FLAGS", ""))))
"""


def probe(**env_over) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_options.KEEP_ENV)}
    env.update(env_over, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(sys.platform != "linux", reason="XLA:CPU on Linux x86 is what the option was measured on")
def test_importing_dpdjax_compiles_reductions_without_ynnpack():
    """The option reaches the compiler: a process that imported dpdjax (import jax first, as a
    user would) has no YNNPACK fusion in a compiled reduction; with DPDJAX_KEEP_XLA_DEFAULTS=1
    the process has XLA's defaults (which on this jaxlib do fuse it into YNNPACK)."""
    mine = probe()
    assert mine["in_effect"] and not mine["ynn"], mine
    default = probe(**{xla_options.KEEP_ENV: "1"})
    assert not default["in_effect"]
    if not default["ynn"]:
        pytest.skip("this jaxlib's XLA:CPU does not use YNNPACK fusions by default: the option has nothing to do")
    user = probe(XLA_FLAGS=f"{xla_options.FLAG}=reduce")
    assert user["ynn"] and user["flags"] == f"{xla_options.FLAG}=reduce"


def test_benchmark_summary_takes_each_variants_best_and_orients_the_ratio():
    def run(variant, scale):
        r = {k: (100.0 * scale if up else 10.0 / scale) for k, up in HIGHER_IS_BETTER.items()}
        return dict(r, variant=variant)
    runs = [run("xla_default", 1.0), run("dpdjax_option", 2.0), run("xla_default", 1.25), run("dpdjax_option", 1.5)]
    s = summarise(runs)
    for k, up in HIGHER_IS_BETTER.items():
        assert s["best"]["xla_default"][k] == pytest.approx(125.0 if up else 8.0)
        assert s["best"]["dpdjax_option"][k] == pytest.approx(200.0 if up else 5.0)
        assert s["speedup_of_option"][k] == pytest.approx(1.6)  # faster either way reads > 1
