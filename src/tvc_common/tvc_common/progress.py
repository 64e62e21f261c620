"""Progress of long work on a terminal: items done of the total, time elapsed, time left.

One status line on stderr, rewritten in place (carriage return), and only when the stream is
a terminal: in a pipe, a log file or CI nothing of it is written, so a command's output there
stays what it was. Lines a command prints anyway go through :meth:`Progress.log`, which
clears the status line first and draws it again after, so the two never mix on a terminal.
``quiet`` silences both.

The time left is the rate of the work finished so far (work per wall second, including any
parallelism) applied to the work still to do. Items may weigh differently (``work``: a live
run's simulated seconds, a file's bytes); an item running longer than the rate says is not
taken as finished: the estimate never drops below the time of the work not yet started.
Pure Python (no rclpy); the clock and the stream are parameters, so a test drives both.
"""

from __future__ import annotations

import os
import shutil
import sys
import threading
import time
import weakref
from typing import Callable, Dict, Optional, TextIO

__all__ = ["Progress", "format_duration"]


def format_duration(seconds: float) -> str:
    """``42 s``, ``3:05`` (minutes:seconds) or ``1:02:03`` (hours:minutes:seconds)."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    h, rest = divmod(s, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


class Progress:
    """Items done of ``total``, elapsed time and time left, on a terminal only.

    Parameters
    ----------
    total : number of items.
    label : what the items are, first on the line (``"live runs"``).
    work : the total work of all items, in any unit (default: ``total``, each item 1).
    stream : where the status line goes (default ``sys.stderr``); it is drawn only if
        ``stream.isatty()``.
    clock : wall seconds (default ``time.monotonic``).
    quiet : nothing at all, not even :meth:`log` lines.
    parallel : items that run at once (a pool's size), for the estimate while some are
        under way and :meth:`start` is not called.
    refresh : redraw the line every this many wall seconds from a background thread, so the
        elapsed time moves during a long item (None or 0: only when something happens).
    width : characters of the line (default: the terminal's width).

    Usage::

        with Progress(len(files), label="import", work=sum(sizes)) as progress:
            for f, size in zip(files, sizes):
                progress.start(f, work=size)
                ...
                progress.log(f"wrote {f}")      # a line the command prints anyway
                progress.done()
    """

    def __init__(self, total: int, *, label: str = "", work: Optional[float] = None,
                 stream: Optional[TextIO] = None, clock: Callable[[], float] = time.monotonic,
                 quiet: bool = False, parallel: int = 1, refresh: Optional[float] = 1.0,
                 width: Optional[int] = None):
        self.total = int(total)
        self.label = label
        self.work_total = float(self.total if work is None else work)
        self.stream = sys.stderr if stream is None else stream
        self.clock = clock
        self.quiet = bool(quiet)
        self.parallel = max(1, int(parallel))
        self.width = width
        self.done_items = 0
        self.done_work = 0.0
        self._t0 = clock()
        self._t_last = 0.0              # elapsed at the last finished item
        self._running: Dict[str, float] = {}   # started, not finished: name -> work
        self._shown = 0                 # characters of the status line on the terminal
        self._lock = threading.RLock()
        self.live = not self.quiet and _is_tty(self.stream)
        self._stop = threading.Event()
        self._ticker: Optional[threading.Thread] = None
        _ALL.add(self)
        if self.live and refresh:
            self._ticker = threading.Thread(target=self._tick, args=(float(refresh),),
                                            name="progress", daemon=True)
            self._ticker.start()
        self._draw()

    # ------------------------------------------------------------------ the estimate
    def elapsed(self) -> float:
        """Wall seconds since the start."""
        return self.clock() - self._t0

    def eta(self) -> Optional[float]:
        """Wall seconds left, or None before the first item has finished."""
        remaining = self.work_total - self.done_work
        if remaining <= 0 or self.done_items >= self.total:
            return 0.0
        if self.done_work <= 0 or self._t_last <= 0:
            return None
        rate = self.done_work / self._t_last          # work per wall second
        items_left = self.total - self.done_items
        if self._running:
            under_way = sum(self._running.values())
        elif items_left > 0:
            under_way = min(self.parallel, items_left) * remaining / items_left
        else:
            under_way = 0.0
        since = self.elapsed() - self._t_last
        not_started = max(0.0, remaining - under_way)
        return max(remaining / rate - since, not_started / rate, 0.0)

    def line(self) -> str:
        """The status line as it is drawn now (without the carriage return)."""
        left = self.eta()
        parts = [f"{self.done_items}/{self.total} done",
                 f"{format_duration(self.elapsed())} elapsed",
                 "time left unknown" if left is None else f"~{format_duration(left)} left"]
        text = (f"{self.label}: " if self.label else "") + ", ".join(parts)
        if self._running:
            text += " (" + ", ".join(self._running) + ")"
        return text

    # ------------------------------------------------------------------ the items
    def start(self, item: str, work: float = 1.0) -> None:
        """Item ``item`` (its name on the line) is under way; it weighs ``work``."""
        with self._lock:
            self._running[item] = float(work)
            self._draw()

    def done(self, item: Optional[str] = None, work: Optional[float] = None) -> None:
        """An item finished: ``item`` (default: the one started last; with none started, one
        of weight ``work``, default 1)."""
        with self._lock:
            if item is None and self._running:
                item = next(reversed(self._running))
            started = self._running.pop(item, None) if item is not None else None
            self.done_work += float(work if work is not None else
                                    started if started is not None else 1.0)
            self.done_items += 1
            self._t_last = self.elapsed()
            self._draw()

    def log(self, line: str, *, tty_only: bool = False, file: Optional[TextIO] = None) -> None:
        """Print ``line`` (to ``file``, default the progress stream) above the status line;
        with ``tty_only`` only when the status line is shown (a line for a person at the
        terminal, not for a log). Nothing when quiet."""
        if self.quiet or (tty_only and not self.live):
            return
        out = self.stream if file is None else file
        with self._lock:
            self._clear()
            print(line, file=out, flush=True)
            self._draw()

    def close(self) -> None:
        """Stop the background redraw and clear the status line."""
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join(timeout=5.0)
            self._ticker = None
        with self._lock:
            self._clear()
            self.live = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ drawing
    def _columns(self) -> int:
        if self.width is not None:
            return self.width
        return shutil.get_terminal_size(fallback=(100, 24)).columns

    def _draw(self) -> None:
        if not self.live:
            return
        # one character short of the width: a line that fills it wraps on some terminals,
        # and the carriage return would then rewrite only its last row
        text = self.line()[:max(10, self._columns() - 1)]
        self.stream.write("\r" + text + "\x1b[K")
        self.stream.flush()
        self._shown = len(text)

    def _clear(self) -> None:
        if self._shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._shown = 0

    def _tick(self, every: float) -> None:
        while not self._stop.wait(every):
            with self._lock:
                self._draw()


#: every Progress of the process, for the fork hooks below
_ALL: "weakref.WeakSet[Progress]" = weakref.WeakSet()


def _before_fork() -> None:
    # a worker forked (the diagnosis's process pool) while the redraw thread writes would
    # inherit the stream's lock held by a thread it does not have: hold every Progress's
    # lock (each write is made under it) across the fork
    for p in list(_ALL):
        p._lock.acquire()


def _after_fork_in_parent() -> None:
    for p in list(_ALL):
        p._lock.release()


def _after_fork_in_child() -> None:
    for p in list(_ALL):
        p.live = False          # the child draws nothing (it has no redraw thread either)
        p._ticker = None
        p._lock.release()


os.register_at_fork(before=_before_fork, after_in_parent=_after_fork_in_parent,
                    after_in_child=_after_fork_in_child)


def _is_tty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):     # no isatty, or a closed file
        return False
