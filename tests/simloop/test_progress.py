"""Progress bars: drawn on a terminal only, with the time left at the rate so far."""

import io

from simloop import progress


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_bar_shows_done_total_and_the_time_left_at_the_rate_so_far(monkeypatch):
    clock = iter([100.0, 110.0, 130.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    screen = Terminal()
    bar = progress.progress_factory(quiet=False, stream=screen)("generating")
    bar(250, 1000)  # 250 in 10 s: 750 more take 30 s
    assert screen.getvalue().endswith("] 250/1000 25/s ETA 0:00:30\x1b[K")
    bar(1000, 1000)
    assert "ETA" not in screen.getvalue().rsplit("\r", 1)[1] and screen.getvalue().endswith("\n")


def test_a_bar_of_slow_jobs_shows_seconds_each_and_what_is_running(monkeypatch):
    clock = iter([0.0, 50.0])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    screen = Terminal()
    bar = progress.progress_factory(quiet=False, stream=screen)("runs")
    bar(2, 6, "2 running, 1 failed")  # 2 runs in 50 s: 4 more take 100 s
    assert screen.getvalue().endswith("] 2/6 25.0 s each ETA 0:01:40 (2 running, 1 failed)\x1b[K")


def test_no_bar_off_a_terminal_or_with_quiet():
    for quiet, screen in ((False, io.StringIO()), (True, Terminal())):
        progress.progress_factory(quiet=quiet, stream=screen)("x")(1, 2)
        assert screen.getvalue() == ""
