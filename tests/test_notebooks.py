"""The tutorial notebooks: each runs top to bottom in small size, and the committed .ipynb files
are what their jupytext sources (``notebooks/NN_name.py``) generate, executed in full size.

The notebooks are generated from the .py files by ``notebooks/build.py`` (jupytext) and run in a
temporary directory (the committed files are never touched), in a kernel of this interpreter,
with ``MPLBACKEND=Agg`` and the training run of notebook 03 in the test's temporary directory.
A failing cell raises ``CellExecutionError`` and fails the test.
"""

import importlib.util
import os
import sys

import jupytext
import nbformat
import pytest

import dpdjax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NB_DIR = os.path.join(ROOT, "notebooks")
CELL_TIMEOUT_S = 600  # per cell, generous: compilation on a loaded 2-core machine
MAX_BYTES = 1_500_000


def load_build():
    spec = importlib.util.spec_from_file_location("dpdjax_notebooks_build", os.path.join(NB_DIR, "build.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


build = load_build()
NAMES = list(build.NAMES)


def outputs(nb, output_type):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == output_type]


def stdout(cell):
    return "".join(o.text for o in cell.outputs if o.output_type == "stream" and o.name == "stdout")


def body(text):
    """A jupytext percent file without its YAML header (which names the jupytext version)."""
    if text.startswith("# ---\n"):
        text = text[text.index("\n# ---\n", 1) + len("\n# ---\n"):]
    return text.lstrip("\n")


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs_small(name, tmp_path):
    nb = build.load(name)
    nb.cells.append(nbformat.v4.new_code_cell("import sys; print(sys.executable)", id="check-interpreter"))
    runs = tmp_path / "runs"
    build.execute(nb, workdir=str(tmp_path), size="small", env={"DPDJAX_NOTEBOOK_OUT": str(runs)},
                  timeout=CELL_TIMEOUT_S)  # a failing cell raises CellExecutionError
    nbformat.write(nb, tmp_path / f"{name}.ipynb")  # for a look after a failure

    assert stdout(nb.cells[-1]).strip() == sys.executable
    assert stdout(nb.cells[1]).startswith("size small")
    assert not outputs(nb, "error")
    assert outputs(nb, "display_data"), "no figure was shown"
    meta = nb.metadata["dpdjax"]
    assert meta["version"] == dpdjax.__version__ and meta["size"] == "small"
    if name.startswith("03"):
        made = os.listdir(runs)
        assert len(made) == 1 and os.path.exists(runs / made[0] / "summary.json")


@pytest.mark.parametrize("name", NAMES)
def test_source_is_python_in_jupytext_form(name):
    """The .py source compiles, is paired with the .ipynb, and is what jupytext itself writes
    (so ``jupytext --sync`` leaves it as it is)."""
    path = build.source_path(name)
    with open(path) as f:
        text = f.read()
    compile(text, path, "exec")
    nb = build.load(name)
    assert nb.metadata["jupytext"]["formats"] == "ipynb,py:percent"
    assert "formats: ipynb,py:percent" in text.split("\n# ---\n", 1)[0]
    assert body(jupytext.writes(nb, fmt="py:percent")) == body(text)
    assert nb.cells[0].cell_type == "markdown" and nb.cells[1].cell_type == "code"


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_matches_source(name):
    problems = build.check(name)
    assert not problems, "\n".join(problems)
    path = build.notebook_path(name)
    committed = nbformat.read(path, as_version=4)
    code = [c for c in committed.cells if c.cell_type == "code"]
    assert stdout(code[0]).startswith("size full"), f"{name}: commit the full-size outputs"
    meta = committed.metadata["dpdjax"]
    assert meta["version"] == dpdjax.__version__, f"{name}: executed with dpdjax {meta['version']}; rerun build.py"
    assert len(meta["commit"]) == 40 and all(ch in "0123456789abcdef" for ch in meta["commit"])
    assert os.path.getsize(path) < MAX_BYTES
