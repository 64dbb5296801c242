"""The tutorial notebooks: each runs top to bottom in small size, and the committed files are
what ``notebooks/build_notebooks.py`` generates, executed in full size.

The notebooks execute in a temporary copy (the committed outputs are never touched), in a
kernel of this interpreter, with ``MPLBACKEND=Agg`` and the training run of notebook 03 in
the test's temporary directory.
"""

import os
import shutil
import subprocess
import sys

import nbformat
import pytest
from ipykernel.kernelspec import write_kernel_spec
from jupyter_client.kernelspec import KernelSpecManager
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NB_DIR = os.path.join(ROOT, "notebooks")
NAMES = ["01_world_and_signals", "02_dpd_and_crlb", "03_training_and_policies"]
CELL_TIMEOUT_S = 600  # per cell, generous: compilation on a loaded 2-core machine
MAX_BYTES = 1_500_000
KERNEL_NAME = "dpdjax-test"


def kernel_manager(kernel_dir, env):
    """A kernel of this interpreter (sys.executable), whatever kernels the machine has installed."""
    write_kernel_spec(os.path.join(kernel_dir, KERNEL_NAME), overrides={"env": env})
    ksm = KernelSpecManager(kernel_dirs=[str(kernel_dir)], ensure_native_kernel=False)
    return KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)


def outputs(nb, output_type):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == output_type]


def stdout(cell):
    return "".join(o.text for o in cell.outputs if o.output_type == "stream" and o.name == "stdout")


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs_small(name, tmp_path):
    path = tmp_path / f"{name}.ipynb"
    shutil.copy(os.path.join(NB_DIR, f"{name}.ipynb"), path)
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    nb.cells.append(nbformat.v4.new_code_cell("import sys; print(sys.executable)", id="check-interpreter"))
    runs = tmp_path / "runs"
    env = {"DPDJAX_NOTEBOOK_SIZE": "small", "DPDJAX_NOTEBOOK_OUT": str(runs), "MPLBACKEND": "Agg"}
    client = NotebookClient(nb, km=kernel_manager(tmp_path / "kernels", env), timeout=CELL_TIMEOUT_S,
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # a failing cell raises CellExecutionError
    nbformat.write(nb, path)

    assert stdout(nb.cells[-1]).strip() == sys.executable
    assert stdout(nb.cells[1]).startswith("size small")
    assert outputs(nb, "display_data"), "no figure was shown"
    if name.startswith("03"):
        made = os.listdir(runs)
        assert len(made) == 1 and os.path.exists(runs / made[0] / "summary.json")


def test_committed_notebooks_match_generator(tmp_path):
    proc = subprocess.run([sys.executable, os.path.join(NB_DIR, "build_notebooks.py"), "--outdir", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for name in NAMES:
        committed_path = os.path.join(NB_DIR, f"{name}.ipynb")
        committed = nbformat.read(committed_path, as_version=4)
        fresh = nbformat.read(tmp_path / f"{name}.ipynb", as_version=4)
        assert [(c.cell_type, c.source) for c in committed.cells] == [(c.cell_type, c.source) for c in fresh.cells], \
            f"{name}: out of date; run python notebooks/build_notebooks.py --execute"
        code = [c for c in committed.cells if c.cell_type == "code"]
        assert all(c.execution_count for c in code), f"{name}: commit it executed (build_notebooks.py --execute)"
        assert stdout(code[0]).startswith("size full"), f"{name}: commit the full-size outputs"
        assert not outputs(committed, "error")
        assert outputs(committed, "display_data"), f"{name}: no figures in the committed outputs"
        assert os.path.getsize(committed_path) < MAX_BYTES
