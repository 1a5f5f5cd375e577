"""The ``samv3d`` command: argument parsing and messages only, no algorithms.

Each subcommand lives in its own module ``samv3d/cli/<name>.py`` defining
``add_parser(subparsers, common)`` (registers the subparser with the shared ``-v``/``-q`` parent
``common``, sets ``func=run``) and ``run(args) -> int``.
Modules are imported when the parser is built, and must import heavy libraries (torch,
open3d) inside ``run`` so ``samv3d --help`` stays instant.

Exit codes: 0 ok, 2 bad input or missing weights (one-line message, traceback only with
``-v``), 1 internal error, 128 + signal when interrupted: 130 for SIGINT (Ctrl-C), 143 for
SIGTERM (``timeout``, job schedulers), 129 for SIGHUP. The three signals are handled alike: the
run stops, its staging is removed, earlier outputs stay as they were (``samv3d.bundle``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
import signal
import sys

from samv3d._version import __version__

# numpy's OpenBLAS threads: the matrix products samv3d makes are skinny ((N, 3) @ (3, 3) point
# transforms), where OpenBLAS's worker threads burn more CPU than they save (one depth
# registration of a 640x480 frame: 65 ms CPU with the default threads, 8 ms with one; loading
# 30 kitchen frames 3.6-4.2 -> 1.8-2.1 CPU s). Set before numpy is first imported (nothing above
# imports it); an explicit OPENBLAS_NUM_THREADS wins. Results are the same bits (one thread or
# many, OpenBLAS splits the rows, not the sums). torch keeps its own thread pool.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# order = order in --help; a module that does not exist yet is skipped
COMMANDS = ["map", "map_batch", "segment", "render", "synth", "eval", "eval_benchmark", "compare", "export", "view", "weights"]

log = logging.getLogger("samv3d")

#: one-shot commands whose process is theirs from the shell: they set the C allocator to keep
#: freed memory for reuse (samv3d.allocator; not view nor map --view, which go on as a server,
#: nor map-batch, whose scenes report their own peak memory)
_OWNS_PROCESS = {"map"}


class _Parser(argparse.ArgumentParser):
    """argparse with the one-line error of every other bad input (exit 2, no usage block)."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="samv3d",
        description="3D instance mapping: multi-view masks lifted into a fused, labelled instance map.",
    )
    p.add_argument("--version", action="version", version=f"samv3d {__version__}")
    common = _Parser(add_help=False)
    common.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug); tracebacks on errors")
    common.add_argument("-q", "--quiet", action="store_true", help="only errors; no progress bars")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"samv3d.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"samv3d.cli.{name}":
                continue
            raise
        mod.add_parser(sub, common)
    return p


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.ERROR if quiet else (logging.DEBUG if verbose >= 2 else logging.INFO)
    logging.basicConfig(level=level, format="%(message)s", stream=sys.stderr)
    log.setLevel(level)


class Interrupted(KeyboardInterrupt):
    """SIGTERM / SIGHUP turned into the same unwinding as Ctrl-C (``signum`` says which)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


_threads_before: set = set()
_joining = False


def _raise_interrupted(signum, frame):
    """Raise :class:`Interrupted`, once the worker threads started during the command have ended
    (:func:`finish_worker_threads`): the signal handler runs in the main thread before the
    exception unwinds the frames whose data those workers still read. A second signal while
    waiting raises at once."""
    global _joining
    if not _joining:
        _joining = True
        try:
            finish_worker_threads(_threads_before)
        finally:
            _joining = False
    raise Interrupted(signum)


@contextlib.contextmanager
def _signals_as_interrupts():
    """SIGINT, SIGTERM and SIGHUP raise :class:`Interrupted` for the duration (main thread only)."""
    import threading

    global _threads_before
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _threads_before = set(threading.enumerate())
    old = {}
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        s = getattr(signal, name, None)
        if s is not None:
            old[s] = signal.signal(s, _raise_interrupted)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def finish_worker_threads(before: set, timeout: float = 60.0) -> list[str]:
    """Wait for SciPy's worker threads started since ``before`` (a set of ``threading.enumerate()``)
    to end, up to ``timeout`` seconds in all; returns the names of those still running.

    An interrupt raised while the main thread joins worker threads (SciPy's
    ``cKDTree.query(workers=-1)`` runs daemon ``threading.Thread`` workers and joins them)
    abandons the workers mid-query: unwinding frees the tree under them, or the interpreter shuts
    down under them, and the process dies with SIGSEGV / SIGABRT (issue 15: exit -11 after
    "interrupted"). Joining them before raising makes the exit clean (they finish their slice of
    the query, seconds at most).
    """
    import threading
    import time

    me = threading.current_thread()
    deadline = time.monotonic() + timeout
    left = []
    for t in threading.enumerate():
        target = getattr(t, "_target", None)  # only SciPy's workers: a server thread (viser) never ends
        if t in before or t is me or not str(getattr(target, "__module__", "")).startswith("scipy."):
            continue
        t.join(max(0.0, deadline - time.monotonic()))
        if t.is_alive():
            left.append(t.name)
    return left


def _interrupt_message(command: str, e: KeyboardInterrupt) -> tuple[str, int]:
    from samv3d.bundle import _COMMITTED

    signum = getattr(e, "signum", signal.SIGINT)
    name = signal.Signals(signum).name
    if _COMMITTED:
        where = f"interrupted ({name}) after the outputs were complete: {_COMMITTED[-1]}"
    else:
        where = f"interrupted ({name}); earlier outputs left as they were, nothing half-written"
    return f"samv3d {command}: {where}", 128 + int(signum)


def main(argv: list[str] | None = None) -> int:
    from samv3d.bundle import _COMMITTED
    from samv3d.errors import InputError

    _COMMITTED.clear()

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    verbose = getattr(args, "verbose", 0)
    quiet = getattr(args, "quiet", False)
    _setup_logging(verbose, quiet)
    try:
        if argv is None and args.command in _OWNS_PROCESS and not getattr(args, "view", False):
            from samv3d.allocator import keep_freed_memory

            keep_freed_memory()  # freed blocks are reused, not faulted in again (samv3d.allocator)
        with _signals_as_interrupts():
            return int(args.func(args) or 0)
    except InputError as e:
        if verbose:
            raise
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"samv3d {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        msg, code = _interrupt_message(args.command, e)
        print(msg, file=sys.stderr)
        return code
    except Exception as e:  # internal error
        if verbose:
            raise
        print(f"samv3d {args.command}: internal error: {type(e).__name__}: {e} (rerun with -v for a traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
