"""Faults injected into `isr-teleop resample` through its selector, which is pickled to every
worker: an episode whose first attempts raise or kill their worker, an episode that blocks.
Attempts and pids are recorded in files under a directory the workers and the driver share.

As a script, it runs the command line with one of these selectors in place of the one the
options describe (same settings, so a later plain run resumes the copy):

    python tests/ray_faults.py block EPISODE MARKS_DIR -- resample SRC DST --executor ray ...
"""

from __future__ import annotations

import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from app.standardize.sources import OfflineSelector


@dataclass(frozen=True)
class FailingSelector(OfflineSelector):
    """`faults` is ((episode, how, failures), ...): the first `failures` attempts at `episode` fail,
    by raising (`how` = "raise") or by killing the worker process ("exit"). Each attempt claims a
    numbered file under `marks`."""

    faults: tuple = ()
    marks: str = ""

    def __call__(self, episode):
        for index, how, failures in self.faults:
            if episode.episode_index != index:
                continue
            attempt = 1
            while True:
                try:
                    os.close(os.open(Path(self.marks) / f"episode-{index}-attempt-{attempt}", os.O_CREAT | os.O_EXCL))
                    break
                except FileExistsError:
                    attempt += 1
            if attempt <= failures:
                if how == "exit":
                    os._exit(3)
                raise RuntimeError(f"injected failure {attempt} of episode {index}")
        return super().__call__(episode)


@dataclass(frozen=True)
class BlockingSelector(OfflineSelector):
    """Episode `episode` writes its worker's pid to `marks`/blocked.pid, then waits (up to two
    minutes) for `marks`/release: a task that is still running when the driver stops."""

    episode: int = 0
    marks: str = ""

    def __call__(self, episode):
        if episode.episode_index == self.episode:
            (Path(self.marks) / "blocked.pid").write_text(str(os.getpid()))
            deadline = time.monotonic() + 120
            while not (Path(self.marks) / "release").exists() and time.monotonic() < deadline:
                time.sleep(0.05)
        return super().__call__(episode)


def with_fault(selector: OfflineSelector, kind: type, marks: Path, **fields) -> OfflineSelector:
    Path(marks).mkdir(parents=True, exist_ok=True)
    return kind(selector.source, selector.params, selector.keyframes, selector.use_capture_times,
                marks=str(marks), **fields)


def attempts_made(marks: Path, episode: int) -> int:
    return len(list(Path(marks).glob(f"episode-{episode}-attempt-*")))


def _main(argv: list[str]) -> int:
    kind, episode, marks, separator, *cli_args = argv
    assert kind == "block" and separator == "--", argv
    # Ctrl-C as in a terminal, whatever the test process left to its children: a child inherits an
    # ignored SIGINT (and Python then keeps it ignored) and a blocked signal mask.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    signal.signal(signal.SIGINT, signal.default_int_handler)
    import app.frontends.cli as cli

    build = cli._selector_from
    cli._selector_from = lambda args, root: with_fault(build(args, root), BlockingSelector, Path(marks),
                                                           episode=int(episode))
    return cli.main(cli_args)


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
