"""The command line and the package's structure: every numeric flag range-checked before any
work, the dpdjax console commands, and imports that run one way (no circle, top level only)."""

import ast
import pathlib
import subprocess
import sys

import pytest

from dpdjax import cli
from dpdjax.baselines import command as baselines_command
from dpdjax.cliutil import numeric_fields

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "dpdjax"

# command -> (main, its flags dataclass, its declared ranges, the flags every call needs)
COMMANDS = {
    "train": (cli.train_main, cli.Args, cli.TRAIN_RANGES, ["--preset", "test"]),
    "baselines": (baselines_command.main, baselines_command.Args, baselines_command.RANGES, []),
    "evaluate": (cli.evaluate_main, cli.EvaluateArgs, cli.EVALUATE_RANGES, ["--run", "nowhere"]),
}


def _out_of_range(lo, hi, kind):
    """Values just outside [lo, hi] (and a huge one past any upper bound)."""
    values = []
    if lo is not None:
        values.append(lo - 1 if kind is int else lo - 0.5)
    if hi is not None:
        values.append(hi + 1 if kind is int else hi + 0.5)
        values.append(10 ** 20)
    return values


def _walk():
    for name, (main, args_cls, ranges, base) in COMMANDS.items():
        fields = numeric_fields(args_cls)
        assert set(fields) <= set(ranges), f"{name}: flags without a declared range: {set(fields) - set(ranges)}"
        for field, kind in fields.items():
            for v in _out_of_range(*ranges[field], kind):
                yield name, main, base, field, v


@pytest.mark.parametrize("name, main, base, field, value", list(_walk()),
                         ids=lambda x: x if isinstance(x, (str, int)) and not callable(x) else "")
def test_every_numeric_flag_is_range_checked_before_any_work(name, main, base, field, value, tmp_path, capsys):
    out = tmp_path / "out"
    flag = "--" + field.replace("_", "-")
    assert main(base + ["--out", str(out), flag, str(value)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {flag}:") and "\n" not in err and "Traceback" not in err, err
    assert not out.exists()  # nothing was started


def test_every_command_has_numeric_flags_walked():
    """The walk above covers each command's integer flags (seed included where there is one)."""
    walked = {(n, f) for n, _, _, f, _ in _walk()}
    assert ("train", "seed") in walked and ("baselines", "seed") in walked and ("evaluate", "step") in walked


def test_a_seed_beyond_32_bits_is_a_one_line_error(tmp_path, capsys):
    assert cli.train_main(["--preset", "test", "--out", str(tmp_path / "o"), "--seed", "99999999999999999999"]) == 2
    err = capsys.readouterr().err
    assert "--seed: must be an integer in [0, 4294967295]" in err and "Traceback" not in err


def test_dpdjax_command_dispatch(capsys):
    assert cli.main([]) == 2
    assert cli.main(["nope"]) == 2 and "nope" in capsys.readouterr().err
    assert cli.main(["--help"]) == 0 and "train" in capsys.readouterr().out
    assert cli.main(["train", "--help"]) == 0 and "--preset" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------
# PACKAGE STRUCTURE
# ---------------------------------------------------------------------------------------
def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports():
    """module -> set of dpdjax modules it imports (at any level), and the nested imports found."""
    graph, nested = {}, []
    for path in PACKAGE.rglob("*.py"):
        name = _module_name(path)
        tree = ast.parse(path.read_text())
        deps = set()
        top = set(id(n) for n in tree.body)
        guarded = set()  # imports under a module-level `if __name__ == "__main__":` guard
        for n in tree.body:
            if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test):
                guarded |= {id(m) for m in ast.walk(n)}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                for m in mods:
                    if m.startswith("dpdjax"):
                        if id(node) not in guarded:
                            deps.add(m)
                if id(node) not in top and id(node) not in guarded:
                    nested.append(f"{name}: {ast.unparse(node)}")
        graph[name] = deps
    return graph, nested


def test_package_imports_run_one_way_at_top_level():
    graph, nested = _imports()
    assert not nested, f"imports inside functions: {nested}"
    known = set(graph)

    def resolve(m):  # `from dpdjax.x import y` depends on dpdjax.x (or its package)
        while m and m not in known:
            m = m.rpartition(".")[0]
        return m

    edges = {a: {resolve(b) for b in bs if resolve(b) and resolve(b) != a} for a, bs in graph.items()}
    state = {}

    def visit(n, stack):
        state[n] = 1
        for m in edges.get(n, ()):
            if state.get(m) == 1:
                raise AssertionError(f"import circle: {' -> '.join(stack + [n, m])}")
            if m not in state:
                visit(m, stack + [n])
        state[n] = 2

    for n in edges:
        if n not in state:
            visit(n, [])


def test_python_m_entry_points_keep_working():
    """`python -m dpdjax.train` and `python -m dpdjax.baselines` answer --help (same flags as
    the dpdjax console commands)."""
    procs = {(module, flag): subprocess.Popen([sys.executable, "-m", module, "--help"], stdout=subprocess.PIPE,
                                              stderr=subprocess.PIPE, text=True)  # both at once
             for module, flag in (("dpdjax.train", "--no-comm"), ("dpdjax.baselines", "--stations"))}
    for (module, flag), p in procs.items():
        stdout, stderr = p.communicate(timeout=120)
        assert p.returncode == 0 and flag in stdout, (module, stderr[-2000:])


# experiment and benchmark commands (argparse): module, flag, a value out of range, flags every call needs
SCRIPT_FLAGS = [
    ("experiments.fig5_learning_curves", "--seeds", "-1", ["--preset", "quick"]),
    ("experiments.compare_methods", "--seeds", "4294967296", ["--preset", "quick"]),
    ("experiments.fig6_episode", "--seed", "-3", ["--preset", "quick"]),
    ("experiments.fig7_geometry", "--seed", "99999999999999999999", ["--preset", "quick"]),
    ("experiments.ablation", "--seeds", "-2", []),
    ("experiments.generalist_curves", "--every", "0", ["--preset", "quick", "--training", "general_quick"]),
    ("experiments.generalist_curves", "--updates", "0", ["--preset", "quick", "--training", "general_quick"]),
    ("experiments.generalist_curves", "--maps-seed", "-1", ["--preset", "quick", "--training", "general_quick"]),
    ("benchmarks.breakdown", "--n-envs", "0", []),
    ("benchmarks.breakdown", "--repeats", "-1", []),
    ("benchmarks.tracker_sums", "--updates", "0", []),
    ("benchmarks.tracker_sums", "--rounds", "0", []),
    ("benchmarks.update_variants", "--updates", "0", ["--compare", "threefry"]),
    ("benchmarks.update_variants", "--rounds", "0", ["--compare", "threefry"]),
    ("benchmarks.env_throughput", "--n-envs", "0", []),
    ("benchmarks.env_throughput", "--steps", "0", []),
    ("benchmarks.env_fast", "--n-envs", "0", []),
    ("benchmarks.env_fast", "--steps", "0", []),
    ("benchmarks.env_fast", "--rounds", "0", []),
    ("benchmarks.xla_options", "--rounds", "0", []),
    ("benchmarks.time_to_quality", "--seeds", "-1", []),
    ("benchmarks.time_to_quality", "--eval-every", "0", []),
    ("benchmarks.time_to_quality", "--updates", "0", []),
    ("benchmarks.lr_decay_screen", "--seeds", "-1", ["--out", "unused.json"]),
    ("benchmarks.lr_decay_screen", "--branch", "0", ["--out", "unused.json"]),
    ("benchmarks.lr_decay_screen", "--from", "0", ["--out", "unused.json"]),
    ("benchmarks.lr_decay_screen", "--eval-every", "0", ["--out", "unused.json"]),
    ("benchmarks.lr_decay_screen", "--start", "1.5", ["--out", "unused.json"]),
    ("benchmarks.lr_decay_screen", "--rho", "-0.1", ["--out", "unused.json"]),
    ("benchmarks.final_bound_anatomy", "--seed", "-1", ["--out", "unused.json"]),
    ("benchmarks.final_bound_anatomy", "--updates", "5", ["--out", "unused.json"]),
    ("benchmarks.sharding_speedup", "--devices", "0", []),
    ("benchmarks.sharding_speedup", "--updates", "0", []),
    ("benchmarks.pipeline_speedup", "--updates", "0", []),
    ("benchmarks.pipeline_speedup", "--rounds", "0", []),
    ("benchmarks.train_throughput", "--updates", "0", []),
    ("benchmarks.train_throughput", "--rounds", "0", ["--against", "test"]),
    ("benchmarks.scaling", "--envs", "0", []),
    ("benchmarks.scaling", "--stations", "1", []),
    ("benchmarks.scaling", "--stations-envs", "0", []),
    ("benchmarks.scaling", "--train-updates", "0", []),
]


@pytest.mark.parametrize("module, flag, value, base", SCRIPT_FLAGS)
def test_experiment_and_benchmark_flags_are_range_checked(module, flag, value, base, tmp_path, capsys, monkeypatch):
    import importlib
    out = tmp_path / "out"
    argv = base + (["--out", str(out)] if module.startswith("experiments") else []) + [flag, value]
    monkeypatch.setattr(sys, "argv", [module] + argv)  # benchmark mains read sys.argv
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as e:
        main(argv) if module.startswith("experiments") else main()
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    kind = "a number" if flag in ("--start", "--rho") else "an integer"  # the float flags
    assert err.startswith(f"error: argument {flag}") and f"must be {kind}" in err and "\n" not in err, err
    assert not out.exists()


def test_no_unchecked_numeric_flag_in_scripts():
    """Every integer or float flag of the experiment and benchmark commands goes through
    cliutil.ranged (so the walk above cannot miss a new one silently)."""
    root = PACKAGE.parent
    for path in list((root / "experiments").glob("*.py")) + list((root / "benchmarks").glob("*.py")):
        text = path.read_text()
        assert "type=int" not in text and "type=float" not in text, path.name
    listed = {(m, f) for m, f, _, _ in SCRIPT_FLAGS}
    for path in list((root / "experiments").glob("*.py")) + list((root / "benchmarks").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "add_argument":
                kinds = [k for k in node.keywords if k.arg == "type" and "ranged" in ast.unparse(k.value)]
                if kinds and path.stem != "cli":
                    flag = node.args[0].value
                    assert (f"{path.parent.name}.{path.stem}", flag) in listed, (path.name, flag)
