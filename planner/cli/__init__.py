"""The ``planner`` command line: a thin entry point over one module per group of commands.

``learn`` (evaluate, train, improve, compare, sweep, bound, optimum), ``fly`` (sim, serve,
bridge, router, zenoh-auth, demo) and ``tools`` (export-plan, bench) each add their own
sub-commands and bodies; ``common`` holds the flags and argument types they share. Here: the
parser that gathers them, the one check every command gets before any work (``--out``), and
:func:`main`, which turns every user error (a broken mission file, an unknown method, a bad
number) into one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

# One BLAS thread, set before numpy loads OpenBLAS: every product here is small (a policy's
# layers, the world's few matrices), and a second BLAS thread that spins on a core another
# process holds made the 100-UAV decision 8x slower (docs/BENCHMARKS.md). A user's own
# setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


from planner.cli import fly, learn, tools
from planner.cli.common import CliError, _Help, _Parser
from policies.learner.errors import CheckpointError
from sim_bridge.world.mission import MissionError, resolve_mission_path

#: Commands whose runs go to a process pool (policies.experiments.runs.execute): Ctrl-C and SIGTERM end
#: them, workers included, and leave at once.
POOL_COMMANDS = ("train", "improve", "train-general", "zero-shot", "compare", "sweep")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hdwdrl-planner")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="planner",
        description="HDWDRL multi-UAV coverage + communication planner",
        formatter_class=_Help,
        epilog="exit status: 0 success, 1 mission not achieved, 2 usage or input error, 130 interrupted (Ctrl-C)",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")

    def command(name: str, text: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=text, description=text, formatter_class=_Help)

    for group in (learn, fly, tools):  # each module adds its own commands, in this order
        group.add_commands(command)
    return p


#: Commands whose --out is a file (the rest: a folder).
_OUT_IS_FILE = ("optimum", "report")


def _check_out(args: argparse.Namespace) -> None:
    """A command's --out is usable before any work starts (a training must not find out after
    46 s that it cannot write): a folder, or one that can be made (its nearest existing parent
    a writable folder); for a file, its folder so. Nothing is created here: a command refused
    for another reason leaves no empty folder behind."""
    out = getattr(args, "out", None)
    if not out:
        return
    path = Path(out)
    if args.command in _OUT_IS_FILE:
        if path.is_dir():
            raise CliError(f"--out {out}: is a folder; give a file name")
        path = path.parent
    if path.exists() and not path.is_dir():
        raise CliError(f"--out {out}: {path} exists and is not a folder")
    existing = next((p for p in (path, *path.absolute().parents) if p.exists()), Path("/"))
    if not existing.is_dir():
        raise CliError(f"--out {out}: cannot create the folder {path} ({existing} is not a folder)")
    try:  # the one sure test (root passes os.access anywhere, yet cannot write /proc): try it
        os.rmdir(tempfile.mkdtemp(prefix=".planner-out-check-", dir=existing))
    except OSError as exc:
        what = "is not writable" if existing == path else f"cannot be created in {existing}"
        raise CliError(f"--out {out}: the folder {path} {what} ({exc.strerror or exc})") from None


def main(argv: Sequence[str] | None = None) -> int:
    # `kill -USR1 <pid>` prints every thread's stack on stderr, without stopping the process:
    # what a hung command is doing (written by the C handler, so even if Python cannot run)
    import contextlib
    import faulthandler
    import signal

    # (not where stderr is no file: main() called in-process, under pytest's capture)
    if hasattr(signal, "SIGUSR1"):
        with contextlib.suppress(AttributeError, ValueError, OSError):
            faulthandler.register(signal.SIGUSR1, all_threads=True)
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "mission", None) is not None:  # (train --resume reads it from its folder)
        args.mission = resolve_mission_path(args.mission)
    if args.command in POOL_COMMANDS:
        # SIGTERM as Ctrl-C: its default would end this process alone, and the pool's workers
        # (children of the forkserver) trained on, on every core, with no one to read their results
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        _check_out(args)
        return int(args.func(args) or 0)
    except (MissionError, CliError, CheckpointError) as exc:
        print(f"planner: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader of stdout left (`planner evaluate --json | head -c 100`): what a shell tool
        # does, quietly, with SIGPIPE's status; the rest of the output goes nowhere, so the flush
        # at exit cannot fail again.
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except KeyboardInterrupt:
        print("planner: interrupted", file=sys.stderr, flush=True)
        if args.command in POOL_COMMANDS:
            # Their workers are stopped already (policies.experiments.runs.execute); the interpreter's exit
            # would still join the process pool's manager thread, which can wait on a worker
            # that was starting when Ctrl-C came (a run beside two busy loops once took over 30 s
            # to end): leave at once.
            sys.stdout.flush()
            os._exit(130)
        return 130
