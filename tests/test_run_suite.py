"""tests/run_suite.py (the test command): a test whose worker process dies is run once more; an
assertion failure is never rerun."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

RUNNER = Path(__file__).with_name("run_suite.py")

CRASHES_ONCE = """
    import os, signal
    from pathlib import Path

    def test_dies_the_first_time(tmp_path_factory):
        marker = Path(os.environ["CRASH_MARKER"])
        if not marker.exists():
            marker.write_text("crashed once")
            os.kill(os.getpid(), signal.SIGSEGV)
"""


def _suite(root: Path, files: dict) -> subprocess.CompletedProcess:
    (root / "tests").mkdir()
    for name, body in files.items():
        (root / "tests" / name).write_text(textwrap.dedent(body))
    env = dict(os.environ, CRASH_MARKER=str(root / "marker"))
    return subprocess.run([sys.executable, str(RUNNER), "tests"], cwd=root, env=env,
                          capture_output=True, text=True, timeout=300)


def test_a_crashed_worker_reruns_that_test_alone(tmp_path):
    r = _suite(tmp_path, {"test_ok.py": "def test_ok():\n    assert True\n", "test_crash.py": CRASHES_ONCE})
    assert (tmp_path / "marker").exists()  # the first pass did crash
    assert r.returncode == 0, r.stdout + r.stderr
    assert "run_suite:   tests/test_crash.py::test_dies_the_first_time" in r.stdout
    assert "tests/test_ok.py" not in r.stdout.split("run_suite:", 1)[1]  # only the crashed test reruns
    assert r.stdout.rstrip().splitlines()[-1].startswith("1 passed")


def test_an_assertion_failure_is_never_rerun(tmp_path):
    r = _suite(tmp_path, {"test_fail.py": "def test_fail():\n    assert 1 == 2\n", "test_crash.py": CRASHES_ONCE})
    assert r.returncode == 1, r.stdout + r.stderr
    assert "run_suite:" not in r.stdout  # a real failure beside the crash: nothing is rerun
    assert "FAILED tests/test_fail.py::test_fail" in r.stdout


def test_a_test_that_always_crashes_fails(tmp_path):
    always = CRASHES_ONCE.replace("if not marker.exists():", "if True:")
    r = _suite(tmp_path, {"test_crash.py": always})
    assert r.returncode != 0
    assert "run_suite:   tests/test_crash.py::test_dies_the_first_time" in r.stdout
