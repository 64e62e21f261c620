import io

import pytest

from tvc_common.progress import Progress, format_duration


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


class FakeStream(io.StringIO):
    def __init__(self, tty):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


def _progress(clock, tty=False, **kw):
    kw.setdefault("refresh", None)
    stream = FakeStream(tty)
    return Progress(kw.pop("total", 4), stream=stream, clock=clock, width=200, **kw), stream


def test_format_duration():
    assert format_duration(0.4) == "0 s"
    assert format_duration(42) == "42 s"
    assert format_duration(185) == "3:05"
    assert format_duration(3723) == "1:02:03"


def test_eta_equal_items_counts_down_and_never_below_the_items_not_started():
    clock = FakeClock()
    p, _ = _progress(clock, total=4)
    assert p.eta() is None                       # nothing finished: no rate yet
    p.start("a")
    clock.t += 10
    p.done()
    # 1 item in 10 s, 3 left: 30 s
    assert p.eta() == pytest.approx(30.0)
    p.start("b")
    clock.t += 5
    assert p.eta() == pytest.approx(25.0)        # b half done at the observed rate
    clock.t += 25
    # b overdue (30 s so far): c and d are not started, 2 x 10 s
    assert p.eta() == pytest.approx(20.0)
    p.done()
    # 2 items in 40 s: the rate is 1 per 20 s, 2 left
    assert p.eta() == pytest.approx(40.0)
    p.done()
    p.done()
    assert p.eta() == 0.0
    assert p.done_items == 4


def test_eta_weighted_items():
    clock = FakeClock()
    p, _ = _progress(clock, total=3, work=10.0)
    p.start("short", work=1.0)
    clock.t += 2.0
    p.done()
    # 1 unit of work in 2 s; 9 left
    assert p.eta() == pytest.approx(18.0)
    p.start("long", work=8.0)
    clock.t += 20.0
    # the long one runs past its 16 s; only the last item (1 unit) is not started
    assert p.eta() == pytest.approx(2.0)


def test_eta_parallel_pool_without_start():
    clock = FakeClock()
    p, _ = _progress(clock, total=6, parallel=2)
    clock.t += 10
    p.done()
    p.done()
    # 2 items in 10 s (two at a time), 4 left: 20 s
    assert p.eta() == pytest.approx(20.0)
    clock.t += 5
    # two under way, half done at that rate: 15 s; the two not started take 10 s
    assert p.eta() == pytest.approx(15.0)
    clock.t += 50
    assert p.eta() == pytest.approx(10.0)


def test_pipe_gets_nothing_but_the_commands_own_lines():
    clock = FakeClock()
    p, stream = _progress(clock, tty=False, label="runs")
    p.start("a")
    clock.t += 3
    p.log("only on a terminal", tty_only=True)
    p.done()
    p.log("a finished")
    p.close()
    assert stream.getvalue() == "a finished\n"


def test_terminal_line_rewritten_in_place_and_cleared():
    clock = FakeClock()
    p, stream = _progress(clock, tty=True, label="runs", total=2)
    p.start("friction [attached]")
    clock.t += 30
    p.done()
    out = stream.getvalue()
    last = out.rsplit("\r", 1)[-1]
    assert "\n" not in out                       # in place: no new line yet
    assert last.startswith("runs: 1/2 done, 30 s elapsed, ~30 s left")
    assert "runs: 0/2 done, 0 s elapsed, time left unknown (friction [attached])" in out
    p.log("friction done")
    out = stream.getvalue()
    # the line is cleared before the log line and drawn again after it
    assert "\r\x1b[Kfriction done\n\rruns: 1/2 done" in out
    p.close()
    assert stream.getvalue().endswith("\r\x1b[K")


def test_quiet_terminal_gets_nothing():
    p, stream = _progress(FakeClock(), tty=True, quiet=True)
    p.start("a")
    p.log("x")
    p.done()
    p.close()
    assert stream.getvalue() == ""


def test_line_cut_to_the_width():
    clock = FakeClock()
    stream = FakeStream(True)
    p = Progress(3, label="a long label", stream=stream, clock=clock, width=20, refresh=None)
    p.start("an item with a long name")
    drawn = stream.getvalue().rsplit("\r", 1)[-1].replace("\x1b[K", "")
    assert len(drawn) == 19
    p.close()


def test_ticker_redraws_a_long_item():
    import time
    stream = FakeStream(True)
    p = Progress(1, stream=stream, refresh=0.01, width=100)
    p.start("long")
    before = stream.getvalue().count("\r")
    time.sleep(0.2)
    p.close()
    assert stream.getvalue().count("\r") > before + 3


def test_a_forked_child_draws_nothing_and_the_parent_goes_on():
    import os
    stream = FakeStream(True)
    p = Progress(2, stream=stream, refresh=0.005, width=100)
    p.start("a")
    pid = os.fork()
    if pid == 0:                      # the child: no status line of its own, no deadlock
        os._exit(0 if not p.live else 3)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert p.live
    p.done()
    assert "1/2 done" in stream.getvalue()
    p.close()
