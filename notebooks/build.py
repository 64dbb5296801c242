"""Regenerate the tutorial notebooks (.ipynb) from their jupytext sources (.py), and execute them.

    python notebooks/build.py --execute                  # all three, full size, outputs saved to notebooks/
    python notebooks/build.py --execute --only 02        # one of them
    python notebooks/build.py --execute --size small --outdir /tmp/nb   # small size, elsewhere
    python notebooks/build.py --outdir /tmp/nb           # sources only, no outputs
    python notebooks/build.py --check                    # are the committed .ipynb in sync with the .py?

``notebooks/NN_name.py`` (jupytext percent format, paired ``formats: ipynb,py:percent``) is
the source of truth; ``notebooks/NN_name.ipynb`` is generated from it and committed executed
in full size, so the figures show on GitHub without running anything. Each executed notebook
records in ``metadata["dpdjax"]`` the package version, the git commit (``git rev-parse HEAD``
when it ran), whether tracked files differed from that commit (``dirty``), the size and the
wall time.

Each notebook reads ``DPDJAX_NOTEBOOK_SIZE`` ("full", the default, or "small": coarse grids,
few realisations and the "test" training preset, for the test suite). Notebook 03 writes its
training run into a fresh temporary directory, inside ``DPDJAX_NOTEBOOK_OUT`` when that is set.
The tests (``tests/test_notebooks.py``) use :func:`load`, :func:`execute` and :func:`check`.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import jupytext
import nbformat

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
NAMES = ("01_world_and_signals", "02_dpd_and_crlb", "03_training_and_policies")
FORMATS = "ipynb,py:percent"
KERNEL_NAME = "dpdjax-python"  # the kernel the build and the tests run: this interpreter
KERNELSPEC = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}  # for readers
CELL_TIMEOUT_S = 1800


def source_path(name: str) -> str:
    return os.path.join(HERE, name + ".py")


def notebook_path(name: str, outdir: str = HERE) -> str:
    return os.path.join(outdir, name + ".ipynb")


def load(name: str) -> nbformat.NotebookNode:
    """The notebook ``name`` read from its .py source, without outputs, with stable cell ids
    (``cell-00``, ...: reviewable diffs) and the pairing metadata."""
    nb = jupytext.read(source_path(name))
    for i, cell in enumerate(nb.cells):
        cell.id = f"cell-{i:02d}"
    nb.metadata["jupytext"] = {"formats": FORMATS}
    nb.metadata["kernelspec"] = dict(KERNELSPEC)
    nb.metadata["language_info"] = {"name": "python"}
    nb.metadata.pop("dpdjax", None)
    nbformat.validate(nb)
    return nb


def write(nb: nbformat.NotebookNode, path: str) -> None:
    jupytext.write(nb, path, fmt="ipynb")


def cell_sources(nb: nbformat.NotebookNode) -> list:
    return [(c.cell_type, c.source) for c in nb.cells]


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def provenance() -> dict:
    """What the outputs were computed with: package version, git HEAD, and whether tracked
    files differed from HEAD at that moment (others may be editing the working tree)."""
    import dpdjax
    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", True
    return {"version": dpdjax.__version__, "commit": commit, "dirty": dirty,
            "commit_note": ("git HEAD when executed; tracked files had uncommitted changes" if dirty
                            else "git HEAD when executed; working tree clean")}


def kernel_manager(kernel_dir: str, env: dict):
    """A kernel manager for this interpreter (sys.executable), whatever kernels are installed.
    ``env`` is added to the kernel's environment (on top of this process's)."""
    from ipykernel.kernelspec import write_kernel_spec
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager
    write_kernel_spec(os.path.join(kernel_dir, KERNEL_NAME), overrides={"env": env})
    ksm = KernelSpecManager(kernel_dirs=[kernel_dir], ensure_native_kernel=False)
    return KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)


def execute(nb: nbformat.NotebookNode, *, workdir: str, size: str, env: dict | None = None,
            timeout: int = CELL_TIMEOUT_S) -> float:
    """Run ``nb`` in place (a failing cell raises ``nbclient.exceptions.CellExecutionError``)
    with ``DPDJAX_NOTEBOOK_SIZE=size`` and ``env``; record :func:`provenance` in
    ``nb.metadata["dpdjax"]``. Returns the wall time in s."""
    from nbclient import NotebookClient
    meta = provenance()
    with tempfile.TemporaryDirectory(prefix="dpdjax_kernel_") as kernel_dir:
        km = kernel_manager(kernel_dir, {"DPDJAX_NOTEBOOK_SIZE": size, "MPLBACKEND": "Agg", **(env or {})})
        client = NotebookClient(nb, km=km, timeout=timeout, record_timing=False,
                                resources={"metadata": {"path": workdir}})
        t0 = time.perf_counter()
        client.execute()
        wall = time.perf_counter() - t0
    nb.metadata["kernelspec"] = dict(KERNELSPEC)
    nb.metadata["dpdjax"] = dict(meta, size=size, wall_s=round(wall, 1))
    return wall


def check(name: str, outdir: str = HERE) -> list:
    """What is wrong with the committed ``name``.ipynb: out of sync with its .py, unexecuted,
    errors, no figures, not full size, no provenance. An empty list when all is well."""
    path = notebook_path(name, outdir)
    if not os.path.exists(path):
        return [f"{name}: {path} missing; run python notebooks/build.py --execute --only {name[:2]}"]
    nb = nbformat.read(path, as_version=4)
    problems = []
    if cell_sources(nb) != cell_sources(load(name)):
        problems.append(f"{name}: cells differ from {name}.py; run python notebooks/build.py --execute --only {name[:2]}")
    if nb.metadata.get("jupytext", {}).get("formats") != FORMATS:
        problems.append(f"{name}: metadata.jupytext.formats is not {FORMATS!r}")
    code = [c for c in nb.cells if c.cell_type == "code"]
    outs = [o for c in code for o in c.outputs]
    if not all(c.execution_count for c in code):
        problems.append(f"{name}: not executed (build.py --execute)")
    if any(o.output_type == "error" for o in outs):
        problems.append(f"{name}: an error in the outputs")
    if not any(o.output_type == "display_data" for o in outs):
        problems.append(f"{name}: no figures in the outputs")
    meta = nb.metadata.get("dpdjax", {})
    if meta.get("size") != "full":
        problems.append(f"{name}: commit the full-size outputs (metadata.dpdjax.size = {meta.get('size')!r})")
    if not meta.get("version") or len(str(meta.get("commit", ""))) != 40:
        problems.append(f"{name}: metadata.dpdjax lacks the version or the commit it was executed at")
    return problems


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--execute", action="store_true", help="run each notebook and save its outputs")
    p.add_argument("--size", choices=("full", "small"), default="full", help="DPDJAX_NOTEBOOK_SIZE when executing")
    p.add_argument("--only", nargs="*", default=None, help="notebook name prefixes, e.g. 01 03")
    p.add_argument("--outdir", default=HERE, help="where to write the .ipynb files (default: notebooks/)")
    p.add_argument("--check", action="store_true", help="check the .ipynb in --outdir against the .py; write nothing")
    args = p.parse_args(argv)
    names = [n for n in NAMES if args.only is None or any(n.startswith(o) for o in args.only)]
    if not names:
        print(f"error: --only {args.only} matches none of {list(NAMES)}", file=sys.stderr)
        return 2
    if args.check:
        problems = [msg for n in names for msg in check(n, args.outdir)]
        print("\n".join(problems) if problems else f"in sync: {', '.join(names)}")
        return 1 if problems else 0
    if args.execute and args.size == "small" and os.path.realpath(args.outdir) == os.path.realpath(HERE):
        print("error: the committed notebooks hold full-size outputs; pass --outdir with --size small",
              file=sys.stderr)
        return 2
    os.makedirs(args.outdir, exist_ok=True)
    for name in names:
        nb = load(name)
        path = notebook_path(name, args.outdir)
        if args.execute:
            wall = execute(nb, workdir=args.outdir, size=args.size)
            m = nb.metadata["dpdjax"]
            print(f"{name}: executed ({args.size}) in {wall:.1f} s at {m['commit'][:12]}"
                  f"{' (dirty tree)' if m['dirty'] else ''}")
        write(nb, path)
        print(f"wrote {os.path.relpath(path)} ({os.path.getsize(path) / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
