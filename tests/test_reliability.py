"""Crash safety of the training CLI: SIGKILL / SIGINT / SIGTERM and resume, corrupt checkpoints,
config mismatch; and `dpdjax evaluate` reading the finished run back."""

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time

import pytest

CMD = [sys.executable, "-m", "dpdjax.train", "--preset", "test", "--no-progress"]
ENV = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _run(args, **kw):
    return subprocess.run(CMD + args, env=ENV, capture_output=True, text=True, timeout=300, **kw)


def _digest(out):
    with open(os.path.join(out, "summary.json")) as f:
        return json.load(f)["params_digest"]


N_UPDATES = 20  # 10 chunks of 2: long enough to be signalled between checkpoints
UPDATES = ["--updates", str(N_UPDATES)]
LATE = 14  # a signal after this checkpoint leaves a short resume


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted run that every test below compares with or copies."""
    out = str(tmp_path_factory.mktemp("ref") / "run")
    p = _run(["--out", out, "--seed", "5"] + UPDATES)
    assert p.returncode == 0, p.stderr[-2000:]
    return out


def _steps(out):
    d = os.path.join(out, "checkpoints")
    return sorted(int(x) for x in os.listdir(d) if x.isdigit()) if os.path.isdir(d) else []


def test_sigkill_then_resume_matches_an_uninterrupted_run(reference, tmp_path):
    out = str(tmp_path / "killed")
    proc = subprocess.Popen(CMD + ["--out", out, "--seed", "5"] + UPDATES, env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and max(_steps(out), default=0) < LATE:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)  # mid-run: after the checkpoint of update LATE (of N_UPDATES)
    proc.wait()
    assert _steps(out), "no checkpoint was written before the kill"
    assert not os.path.exists(os.path.join(out, "summary.json"))
    p = _run(["--out", out, "--seed", "5", "--resume"] + UPDATES)
    assert p.returncode == 0, p.stderr[-2000:]
    assert _digest(out) == _digest(reference)
    rows = [json.loads(l) for l in open(os.path.join(out, "metrics.jsonl"))]
    assert [r["update_end"] for r in rows] == list(range(2, N_UPDATES + 1, 2))


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_stops_cleanly_and_the_printed_command_resumes(reference, tmp_path, sig, status):
    """A real SIGINT / SIGTERM between checkpoints: no traceback, one line naming the
    update, the latest checkpoint and the resume command, exit 128 + signum; running that
    command reproduces the uninterrupted run's parameters."""
    out = str(tmp_path / "signalled")
    proc = subprocess.Popen(CMD + ["--out", out, "--seed", "5"] + UPDATES, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    first = LATE if sig == signal.SIGINT else 2  # SIGINT late (a short resume), SIGTERM at the first checkpoint
    while time.time() < deadline and max(_steps(out), default=0) < first:
        time.sleep(0.02)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == status, (proc.returncode, stderr[-2000:])
    assert "Traceback" not in stderr
    (line,) = [l for l in stderr.splitlines() if l.strip()]
    assert line.startswith(f"stopped by {signal.Signals(sig).name} after update ")
    update = int(line.split("after update ")[1].split(":")[0])
    assert update == max(_steps(out)) and f"checkpoints/{update}" in line
    assert not os.path.exists(os.path.join(out, "summary.json"))
    rows = [json.loads(l) for l in open(os.path.join(out, "metrics.jsonl"))]
    assert rows[-1]["update_end"] == update  # the checkpoint and its metrics row, never half of a chunk
    command = line.split("resume with: ")[1]
    words = shlex.split(command)
    assert words[1:3] == ["-m", "dpdjax.train"] and "--resume" in words
    assert "--updates" in words  # the command repeats every flag that shapes the run
    if sig == signal.SIGTERM:
        return  # the resume path is the same for both signals: run it once, for SIGINT
    p = subprocess.run([sys.executable] + words[1:] + ["--no-progress"], env=ENV, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert _digest(out) == _digest(reference)


def test_corrupt_latest_checkpoint_falls_back_to_the_previous(reference, tmp_path):
    out = str(tmp_path / "corrupt")
    shutil.copytree(reference, out)
    steps = _steps(out)
    assert len(steps) >= 2
    latest = os.path.join(out, "checkpoints", str(steps[-1]))
    for root, _, files in os.walk(latest):
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"garbage")
    p = _run(["--out", out, "--seed", "5", "--resume"] + UPDATES)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "unreadable" in p.stderr
    assert _digest(out) == _digest(reference)  # redone from the previous checkpoint, same result


def test_resume_with_another_config_is_refused(reference, tmp_path, capsys):
    """In process (the refusal comes before any compilation): one line, status 2."""
    from dpdjax.cli import train_main
    out = str(tmp_path / "other")
    shutil.copytree(reference, out)
    base = ["--preset", "test", "--out", out, "--resume", "--no-progress"] + UPDATES
    assert train_main(base + ["--seed", "5", "--no-comm"]) == 2
    err = capsys.readouterr().err
    assert "another config" in err and "Traceback" not in err
    assert train_main(base + ["--seed", "6"]) == 2 and "seed" in capsys.readouterr().err


def test_no_checkpoint_to_resume_is_a_clear_error(tmp_path, capsys):
    from dpdjax.cli import train_main
    out = str(tmp_path / "empty")
    os.makedirs(out)
    assert train_main(["--preset", "test", "--out", out, "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "nothing to resume" in err and "Traceback" not in err


def test_all_checkpoints_corrupt_is_a_clear_error(reference, tmp_path, capsys):
    from dpdjax.cli import train_main
    out = str(tmp_path / "allbad")
    shutil.copytree(reference, out)
    for step in _steps(out):
        for root, _, files in os.walk(os.path.join(out, "checkpoints", str(step))):
            for f in files:
                with open(os.path.join(root, f), "wb") as fh:
                    fh.write(b"garbage")
    with pytest.warns(UserWarning, match="unreadable"):
        assert train_main(["--preset", "test", "--out", out, "--seed", "5", "--resume", "--no-progress"] + UPDATES) == 2
    err = capsys.readouterr().err
    assert "no readable checkpoint" in err


@pytest.mark.parametrize("argv, expect", [
    (["--preset", "nope", "--out", "x"], "preset"),
    (["--seed", "abc", "--out", "x"], "seed"),
    (["--bogus", "1", "--out", "x"], "bogus"),
    (["--preset", "smoke"], "out"),
])
def test_bad_flags_give_one_line_errors(argv, expect, capsys):
    from dpdjax.cli import train_main
    assert train_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and expect in err and "\n" not in err and "Traceback" not in err


def test_hparams_are_recorded_and_guard_resume(reference, tmp_path):
    """config.json records the HParams a run trained with, load_run returns them, and resuming
    with other HParams (cli.run(..., hparams=...)) is refused."""
    from dpdjax.cli import Args, run
    from dpdjax.config import PRESETS, HParams
    from dpdjax.errors import UsageError
    from dpdjax.runio import load_run
    import dataclasses

    from dpdjax.config import config_from_dict, hparams_from_dict
    from dpdjax.runio import read_run_config
    _, runner, meta = load_run(reference)
    assert meta["hparams"] == PRESETS["test"].hparams and int(runner.update) == N_UPDATES
    saved = read_run_config(reference)  # the preset's config with the --updates override, its HParams
    assert config_from_dict(saved["train"]) == dataclasses.replace(PRESETS["test"].config, n_updates=N_UPDATES)
    assert hparams_from_dict(saved["hparams"]) == PRESETS["test"].hparams
    out = str(tmp_path / "hp")
    shutil.copytree(reference, out)
    with pytest.raises(UsageError, match="hparams"):
        run(Args(out=out, preset="test", seed=5, resume=True, progress=False, updates=N_UPDATES), hparams=HParams(lr=5e-4))


def test_evaluate_command_reproduces_the_summary(reference, tmp_path):
    """`dpdjax evaluate` on the finished reference run gives the bounds its summary.json reports
    (same fixed evaluation episodes) and writes the JSON and the figure."""
    from dpdjax.cli import main
    summary = json.loads(open(os.path.join(reference, "summary.json")).read())
    out = tmp_path / "eval"
    assert main(["evaluate", "--run", reference, "--out", str(out), "--no-baselines"]) == 0
    result = json.loads((out / "evaluation.json").read_text())
    for k in ("final_bound_m", "random_bound_m", "initial_bound_m", "final_clumped_fraction"):
        assert result[k] == pytest.approx(summary[k], rel=1e-6), k
    assert result["n_episodes"] == summary["eval_episodes"] and result["step"] == N_UPDATES
    assert (out / "evaluation.png").stat().st_size > 10_000
