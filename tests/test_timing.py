"""dpdjax.timing's interleaved rounds: the order of the calls, the round index, and wall and CPU
seconds that bound what the calls did (sleep: wall only; a busy loop: both)."""

import time

from dpdjax.timing import interleaved, interleaved_best


def _busy(seconds: float) -> int:
    t0, n = time.process_time(), 0
    while time.process_time() - t0 < seconds:
        n += 1
    return n


def test_interleaved_takes_the_calls_in_turn_and_times_each():
    order = []
    calls = {"sleep": lambda r: (order.append(("sleep", r)), time.sleep(0.02))[0],
             "busy": lambda r: (order.append(("busy", r)), _busy(0.02))[0]}
    times = interleaved(calls, 3)
    assert order == [("sleep", 0), ("busy", 0), ("sleep", 1), ("busy", 1), ("sleep", 2), ("busy", 2)]
    assert set(times) == {"sleep", "busy"} and all(len(v) == 3 for v in times.values())
    for wall, cpu in times["sleep"]:
        assert wall >= 0.02 and cpu < 0.015  # asleep: wall time passes, CPU time hardly
    for wall, cpu in times["busy"]:
        assert cpu >= 0.02 and wall >= cpu * 0.5


def test_interleaved_best_is_the_minimum_over_rounds_of_best_of():
    calls = []

    def slow_then_fast(x):
        calls.append(x)
        time.sleep(0.05 if len(calls) <= 2 else 0.01)  # the first round's warm-up and call are slow
        return x

    best = interleaved_best({"f": (slow_then_fast, (1,))}, rounds=3, repeats=1)
    assert len(calls) == 6  # each round: best_of's warm-up call and one timed call
    wall, cpu = best["f"]
    assert 0.01 <= wall < 0.05 and cpu < 0.01  # a fast call, not a slow one
