"""Progress of long jobs, and stopping them on a signal without losing finished work.

A :class:`Reporter` writes status lines (one per phase: loading data, loading the
model, resuming) and one progress display per task to stderr, so stdout keeps only
results: a rich bar on a terminal, otherwise a plain line every ``every`` seconds and
one when the task ends. ``quiet`` silences both. The evaluation runner reports to the
reporter made current by :func:`reporting` (none: silent), so library callers and
tests stay quiet unless they ask.

:func:`signals_raise` turns SIGINT and SIGTERM into :class:`Interrupted` (a
``KeyboardInterrupt``), so a job unwinds normally: finished episodes are already in
``results.jsonl``, and the command reports them and exits with 128 + the signal.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
from typing import Callable, Iterator, Optional, TextIO

PLAIN_EVERY_SECONDS = 30.0
"""Seconds between two plain progress lines when stderr is not a terminal."""


def clock_text(seconds: Optional[float]) -> str:
    """``H:MM:SS`` (``?`` when unknown)."""
    if seconds is None:
        return "?"
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def resuming_message(done: int, total: int, where: object) -> str:
    return f"resuming: {done} of {total} episodes already done in {where}"


def interrupted_message(saved: Optional[int], total: Optional[int], where: object) -> str:
    """The one line a stopped evaluation prints (``total`` None: stopped before the
    episodes were known; ``saved`` None: a job that keeps nothing until it ends)."""
    if saved is None:
        return f"interrupted: nothing written to {where}"
    if total is None:
        return "interrupted while loading; run the same command again to continue"
    return f"interrupted: {saved} of {total} episodes saved in {where}; run the same command again to resume"


class Task:
    """One job's count of ``unit`` done out of ``total`` (``done`` of them before this
    process started), with an optional rate (``rate_unit`` per second, e.g. decisions)."""

    def __init__(self, reporter: "Reporter", label: str, total: int, done: int = 0, unit: str = "episodes",
                 rate_unit: Optional[str] = None):
        self.reporter = reporter
        self.label = label
        self.total = total
        self.done = self.resumed = done
        self.unit = unit
        self.rate_unit = rate_unit
        self.counted = 0
        self.started = self.last_line = reporter.clock()
        self._bar = None
        if reporter.quiet:
            return
        if reporter.terminal:
            self._bar = reporter.rich_bar()
            self._bar.start()
            self._bar_id = self._bar.add_task(label, total=total, completed=done, info=self.info())

    def elapsed(self) -> float:
        return self.reporter.clock() - self.started

    def eta(self) -> Optional[float]:
        """Seconds left at this process's pace so far (None before its first unit)."""
        new = self.done - self.resumed
        return self.elapsed() / new * (self.total - self.done) if new > 0 else None

    def info(self, final: bool = False) -> str:
        parts = []
        if self.rate_unit is not None:
            seconds = self.elapsed()
            rate = self.counted / seconds if seconds > 0 else 0.0
            parts.append(f"{rate:.2f} {self.rate_unit}/s")
        parts.append(f"{clock_text(self.elapsed())} elapsed" if final else f"ETA {clock_text(self.eta())}")
        return ", ".join(parts)

    def line(self, final: bool = False) -> str:
        return f"{self.label}: {self.done}/{self.total} {self.unit}, {self.info(final)}"

    def advance(self, count: int = 1) -> None:
        """``count`` more units done."""
        self.done += count
        self._show()

    def count(self, count: int) -> None:
        """``count`` more of the rate's unit (e.g. decisions taken)."""
        self.counted += count
        self._show()

    def _show(self) -> None:
        if self.reporter.quiet:
            return
        if self._bar is not None:
            self._bar.update(self._bar_id, completed=self.done, info=self.info())
        elif self.reporter.clock() - self.last_line >= self.reporter.every:
            self.last_line = self.reporter.clock()
            self.reporter.write(self.line())

    def close(self) -> None:
        if self._bar is not None:
            self._bar.update(self._bar_id, completed=self.done, info=self.info(final=True))
            self._bar.stop()
            self._bar = None
        elif not self.reporter.quiet:
            self.reporter.write(self.line(final=True))

    def __enter__(self) -> "Task":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Reporter:
    """Where status lines and progress go: ``stream`` (default stderr), as a rich bar
    when ``terminal`` (default: the stream is a terminal), else as plain lines."""

    def __init__(self, quiet: bool = False, stream: Optional[TextIO] = None, terminal: Optional[bool] = None,
                 every: float = PLAIN_EVERY_SECONDS, clock: Callable[[], float] = time.monotonic):
        self.quiet = quiet
        self.stream = stream
        self.terminal = bool(self.out.isatty()) if terminal is None else terminal
        self.every = every
        self.clock = clock

    @property
    def out(self) -> TextIO:
        return self.stream if self.stream is not None else sys.stderr

    def write(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def status(self, text: str) -> None:
        """One line about the phase the job is in (nothing when quiet)."""
        if not self.quiet:
            self.write(text)

    def task(self, label: str, total: int, done: int = 0, unit: str = "episodes",
             rate_unit: Optional[str] = None) -> Task:
        return Task(self, label, total, done, unit, rate_unit)

    def rich_bar(self):
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

        console = Console(file=self.out, force_terminal=True if self.stream is not None else None)
        return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TextColumn("{task.fields[info]}"), console=console, redirect_stdout=False)


SILENT = Reporter(quiet=True, terminal=False)
_current = [SILENT]


def current_reporter() -> Reporter:
    """The reporter of the job running now (:func:`reporting`); a silent one outside any."""
    return _current[-1]


@contextlib.contextmanager
def reporting(reporter: Reporter) -> Iterator[Reporter]:
    _current.append(reporter)
    try:
        yield reporter
    finally:
        _current.remove(reporter)


class Interrupted(KeyboardInterrupt):
    """A job stopped by a signal; ``exit_code`` is 128 + its number (130 SIGINT, 143 SIGTERM)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.exit_code = 128 + signum


def exit_code_of(stop: KeyboardInterrupt) -> int:
    return getattr(stop, "exit_code", 128 + signal.SIGINT)


@contextlib.contextmanager
def signals_raise() -> Iterator[None]:
    """Within the block SIGINT and SIGTERM raise :class:`Interrupted` (main thread only;
    elsewhere the handlers stay as they are)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise Interrupted(signum)

    saved = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)


__all__ = ["PLAIN_EVERY_SECONDS", "Reporter", "Task", "SILENT", "current_reporter", "reporting", "Interrupted",
           "exit_code_of", "signals_raise", "resuming_message", "interrupted_message", "clock_text"]
