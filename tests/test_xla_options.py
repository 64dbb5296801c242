"""dpdjax's XLA:CPU options (dpdjax.xla_options): XLA's defaults stand unless asked for, the
process-wide option when asked for (and the user's own choice over it), and ``error_bounds``
compiled with wide vectors when called directly, the plain program inside transformations."""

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
    assert xla_options.apply_if_requested({}) == "not requested"
    asked = {xla_options.IMPORT_ENV: "1"}
    assert xla_options.apply_if_requested(asked) == "set" and asked["XLA_FLAGS"] == xla_options.OPTION


PROBE = """
import json, os, jax, jax.numpy as jnp
import dpdjax
from dpdjax.xla_options import in_effect
f = jax.jit(lambda x: jnp.sum(jnp.exp(x) * 2.0, axis=0))
text = f.lower(jnp.ones((8, 4096))).compile().as_text()
print(json.dumps(dict(ynn="ynn_fusion" in text, in_effect=in_effect(), flags=os.environ.get("XLA_FLAGS", ""))))
"""


def probe(**env_over) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", xla_options.KEEP_ENV)}
    env.update(env_over, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(sys.platform != "linux", reason="XLA:CPU on Linux x86 is what the option was measured on")
def test_importing_dpdjax_keeps_xlas_defaults_unless_asked():
    """A process that imports dpdjax (import jax first, as a user would) compiles with XLA's
    defaults (on this jaxlib a reduction goes to a YNNPACK fusion); with DPDJAX_NO_YNN_FUSIONS=1
    the option reaches the compiler (no YNNPACK fusion), and the user's own XLA_FLAGS stand over it."""
    default = probe()
    assert not default["in_effect"] and xla_options.FLAG not in default["flags"], default
    if not default["ynn"]:
        pytest.skip("this jaxlib's XLA:CPU does not use YNNPACK fusions by default: the option has nothing to do")
    asked = probe(**{xla_options.IMPORT_ENV: "1"})
    assert asked["in_effect"] and not asked["ynn"], asked
    user = probe(**{xla_options.IMPORT_ENV: "1", "XLA_FLAGS": f"{xla_options.FLAG}=reduce"})
    assert user["ynn"] and user["flags"] == f"{xla_options.FLAG}=reduce"


def test_error_bounds_is_compiled_with_wide_vectors_at_top_level_and_plain_inside_transformations():
    """``error_bounds`` called directly runs the program compiled with WIDE_VECTORS, inside jit,
    grad and vmap the plain program (JAX refuses compiler options on a nested jit); it writes its
    sums over stations and regions out, so neither program has a reduction handed to YNNPACK
    (NO_YNN_FUSIONS would change nothing); every route gives the same bounds to float32 rounding."""
    import jax
    import jax.numpy as jnp

    from dpdjax.crlb import error_bounds
    from dpdjax.physics import World

    world = World.create(n_elements=4)
    st = jax.random.uniform(jax.random.PRNGKey(0), (4096, 3, 2), minval=-3000.0, maxval=3000.0)
    seen = []
    real_tuned = error_bounds.tuned
    error_bounds.tuned = lambda *a: seen.append("tuned") or real_tuned(*a)
    try:
        direct = error_bounds(world, st)
        inside_jit = jax.jit(lambda s: error_bounds(world, s))(st)
    finally:
        error_bounds.tuned = real_tuned
    assert seen == ["tuned"]  # the direct call, not the one traced inside jit
    for program in (error_bounds.tuned, error_bounds.plain):
        assert "ynn_fusion" not in program.lower(world, st).compile().as_text()
    plain_bounds = error_bounds.plain(world, st)
    option = jax.jit(error_bounds.plain, compiler_options=xla_options.NO_YNN_FUSIONS)(world, st)
    inside_vmap = jax.vmap(lambda s: error_bounds(world, s))(st.reshape(64, 64, 3, 2)).reshape(-1)
    # float32 rounding, up to ~4e-5 relative in the near-collinear geometries of this uniform
    # draw (the determinant's cancellation)
    for other in (plain_bounds, option, inside_jit, inside_vmap):
        assert jnp.allclose(direct, other, rtol=1e-4, atol=0.0)
    grad_direct = jax.grad(lambda s: error_bounds(world, s).sum())(st)
    grad_jit = jax.jit(jax.grad(lambda s: error_bounds(world, s).sum()))(st)
    assert jnp.allclose(grad_direct, grad_jit, rtol=1e-4, atol=1e-6)


def test_benchmark_summary_takes_each_variants_best_and_orients_the_ratio():
    def run(variant, scale):
        r = {k: (100.0 * scale if up else 10.0 / scale) for k, up in HIGHER_IS_BETTER.items()}
        return dict(r, variant=variant)
    runs = [run("xla_default", 1.0), run("dpdjax_option", 2.0), run("wide_vectors", 0.5),
            run("xla_default", 1.25), run("dpdjax_option", 1.5), run("wide_vectors", 0.25)]
    s = summarise(runs)
    for k, up in HIGHER_IS_BETTER.items():
        assert s["best"]["xla_default"][k] == pytest.approx(125.0 if up else 8.0)
        assert s["best"]["dpdjax_option"][k] == pytest.approx(200.0 if up else 5.0)
        assert s["speedup_of_option"][k] == pytest.approx(1.6)  # faster either way reads > 1
        assert s["speedup_of_wide_vectors"][k] == pytest.approx(0.4)  # slower either way reads < 1
    assert "speedup_of_wide_vectors" not in summarise(runs[:2])  # a variant without runs is left out
