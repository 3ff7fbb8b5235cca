"""The training progress: updates/s from the loop, plain lines when the console is not a terminal."""

from __future__ import annotations

import io
import time

from rich.console import Console

from composable_sql.training.algos import train_on_task
from composable_sql.training.progress import LOG_TICKS, stats_text, training_progress
from tests.helpers import TINY_SQL


def test_stats_text_names_every_field():
    text = stats_text({"steps_per_s": 95.4, "updates_per_s": 190.2, "return": -77.04, "success": 1.0,
                       "eval_return": -76.9})
    assert text == "95 steps/s  190 updates/s  return -77.0  success 100%  eval -76.9"
    assert stats_text({"steps_per_s": 3.0}) == "3 steps/s"  # before the first episode ends


def test_a_log_gets_whole_plain_lines_at_each_tenth_and_the_end():
    out = io.StringIO()
    console = Console(file=out, force_terminal=False, width=40)  # narrow: a live bar would be cut
    with training_progress(1000, "sql reach-left", console=console) as tick:
        for step in range(50, 1001, 50):
            tick(step, {"steps_per_s": 90.0, "updates_per_s": 88.0, "return": -77.0})
    lines = out.getvalue().splitlines()
    assert len(lines) == LOG_TICKS
    assert lines[0] == "sql reach-left  100/1000  90 steps/s  88 updates/s  return -77.0"
    assert lines[-1].startswith("sql reach-left  1000/1000  ")
    assert "…" not in out.getvalue()


def test_a_short_run_still_logs_its_end():
    out = io.StringIO()
    with training_progress(7, "sql multigoal", console=Console(file=out, force_terminal=False)) as tick:
        tick(7, {"steps_per_s": 1.0})
    assert out.getvalue().splitlines() == ["sql multigoal  7/7  1 steps/s"]


def test_the_loop_reports_updates_per_second_only_once_learning_starts():
    seen: list[tuple[int, dict]] = []
    loop = {"warmup_steps": 100, "learning_starts": 100, "eval_every": 0, "eval_episodes": 1}
    train_on_task("multigoal", "sql", steps=200, seed=0, overrides=TINY_SQL, train_overrides=loop,
                  progress=lambda t, s: seen.append((t, s)))
    assert [t for t, _ in seen] == [50, 100, 150, 200]
    assert seen[0][1]["updates_per_s"] == 0.0  # steps 1-50: warm-up, no gradient step
    assert seen[2][1]["updates_per_s"] > 0.0 and seen[3][1]["updates_per_s"] > 0.0
    assert all(s["steps_per_s"] > 0.0 for _, s in seen)


def test_the_rate_after_an_evaluation_counts_training_time_only():
    """An evaluation (here one that takes a second, as a recording can) is not training: the tick after it reports
    the loop's own rate, not 50 steps over the evaluation's second."""
    seen: list[tuple[int, dict]] = []
    loop = {"warmup_steps": 1000, "learning_starts": 1000, "eval_every": 100, "eval_episodes": 1}

    def slow_eval(t: int, policy) -> None:
        if t == 100:
            time.sleep(1.0)

    out = train_on_task("multigoal", "sql", steps=200, seed=0, overrides=TINY_SQL, train_overrides=loop,
                        progress=lambda t, s: seen.append((t, s)), on_eval=slow_eval)
    rates = {t: s["steps_per_s"] for t, s in seen}
    assert list(rates) == [50, 100, 150, 200]
    assert rates[100] > 200.0  # 50 uniform-random multigoal steps take milliseconds; counting the second: < 50
    curve = out.result.curve
    assert curve[0]["wall_s"] - curve[0]["train_wall_s"] >= 1.0  # the evaluation's time is kept apart in the curve
