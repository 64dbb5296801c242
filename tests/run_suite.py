"""The test command (``make test``): the suite on 2 workers, and one rerun of a test whose worker
process died.

    python tests/run_suite.py [PYTEST ARGS ...]     (default: tests)

Runs ``pytest -q -n 2 --dist loadfile --durations=30`` (the 30 slowest tests are listed at the end)
and reads its JUnit report. A test whose xdist worker
died under it (a native crash of the process, reported as ``worker 'gwN' crashed while
running ...``) says nothing about the code it tests, so such tests, and only those, are run once
more, in one fresh single process. The exit status is pytest's own unless every failure
of the first pass was a worker crash; then it is the rerun's. An assertion failure or an error is
never rerun: one of those anywhere fails the command. Every rerun is printed with the reason.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from typing import List, Sequence, Tuple

CRASH_MARK = "crashed while running"
"""What pytest-xdist writes in the report of a test whose worker process died."""


def failures(junit_path: str) -> Tuple[List[str], List[str]]:
    """(crashed, other): pytest node ids of the failed or errored test cases of a JUnit report;
    ``crashed`` those whose worker died under them."""
    crashed, other = [], []
    for case in ET.parse(junit_path).getroot().iter("testcase"):
        bad = [child for child in case if child.tag in ("failure", "error")]
        if not bad:
            continue
        node = node_id(case)
        text = " ".join((b.get("message") or "") + (b.text or "") for b in bad)
        (crashed if CRASH_MARK in text else other).append(node)
    return crashed, other


def node_id(case: ET.Element) -> str:
    """The pytest node id of a JUnit ``testcase`` (``classname`` is the dotted module path)."""
    classname, name = case.get("classname", ""), case.get("name", "")
    parts = classname.split(".")
    # the module is the longest dotted prefix that is a file; the rest are classes
    for cut in range(len(parts), 0, -1):
        path = os.path.join(*parts[:cut]) + ".py"
        if os.path.exists(path):
            return "::".join([path, *parts[cut:], name])
    return f"{classname}::{name}"


def run(args: Sequence[str], junit_path: str) -> int:
    cmd = [sys.executable, "-m", "pytest", *args, f"--junitxml={junit_path}"]
    print("+", " ".join(cmd), flush=True)
    return subprocess.call(cmd)


def main(argv: Sequence[str] | None = None) -> int:
    targets = list(sys.argv[1:] if argv is None else argv) or ["tests"]
    with tempfile.TemporaryDirectory() as tmp:
        first = os.path.join(tmp, "first.xml")
        rc = run(["-q", "-n", "2", "--dist", "loadfile", "--durations=30", *targets], first)
        if rc == 0 or not os.path.exists(first):
            return rc
        crashed, other = failures(first)
        if other or not crashed:
            return rc
        print(f"\nrun_suite: the worker process died under {len(crashed)} test(s); each is run once "
              "more in a fresh process (an assertion failure is never rerun):", flush=True)
        for node in crashed:
            print(f"run_suite:   {node}", flush=True)
        return run(["-q", *crashed], os.path.join(tmp, "rerun.xml"))


if __name__ == "__main__":
    sys.exit(main())
