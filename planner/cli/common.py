"""What every command of the ``planner`` command line shares: argument types with one-line errors,
the flags several commands take (each defined once, so each is validated the same way), and
the helpers that turn flags into a planner, zenoh endpoints, a signing key or a live view."""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import sys


class CliError(Exception):
    """A user error found after parsing; printed as one line."""


class _Parser(argparse.ArgumentParser):
    """argparse prints the usage block before an error; an operator wants just the error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _number(kind: type, low: float, strict: bool):
    """An argparse type: a number of ``kind`` above ``low`` (or at least ``low``), one-line errors."""
    word = "an integer" if kind is int else "a number"
    rule = "must be positive" if strict else "must not be negative"

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not {word}: {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
        if not (v > low if strict else v >= low):
            raise argparse.ArgumentTypeError(f"{rule}, got {v}")
        return v

    return parse


_positive_int = _number(int, 0, strict=True)


_nonneg_int = _number(int, 0, strict=False)


_nonneg_float = _number(float, 0.0, strict=False)


_positive_float = _number(float, 0.0, strict=True)


def _speedup(text: str) -> float:
    """A time warp the clocks can keep: finite, 0.001..10,000 (1e-300 would make a slot last
    forever, inf every slot instantaneous)."""
    v = _positive_float(text)
    if not 1e-3 <= v <= 1e4:
        raise argparse.ArgumentTypeError(f"must be within 0.001..10000, got {v:g}")
    return v


def _seed(text: str) -> int:
    v = _nonneg_int(text)
    if v >= 2**32:
        raise argparse.ArgumentTypeError(f"must be below 2**32, got {v}")
    return v


def _probability(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {v}")
    return v


def _method(text: str) -> str:
    """An argparse type for ``--method``: a registered planner name or MODULE:NAME / FILE.py:NAME."""
    from policies.registry import planner_names

    names = planner_names()
    if text in names or ":" in text:
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(names)}, or MODULE:NAME)")


def _add_planner_args(p: argparse.ArgumentParser, default: str, fallback: str = "none") -> None:
    """``--method`` / ``--policy`` / ``--fallback``, the same on every command that flies a planner."""
    from policies.learner.checkpoint import SHIPPED_DIR
    from policies.learner.methods import METHODS
    from policies.planners.reference import PLANNERS
    from policies.registry import planner_names

    # A learned method flies its shipped policy; one that ships none for any mission needs --policy.
    bare = [m for m in METHODS if not any(SHIPPED_DIR.glob(f"*-{m}.pt"))]
    p.add_argument(
        "--method",
        type=_method,
        metavar="NAME",
        help=f"planner: {', '.join(planner_names())} (a learned method flies its shipped policy unless --policy "
        f"is given{'; ' + ', '.join(bare) + ' ship none: give --policy' if bare else ''}), or your own as "
        f"MODULE:NAME or FILE.py:NAME (docs/PLANNERS.md); default: {default}",
    )
    p.add_argument("--policy", metavar="FILE", help="checkpoint (.pt) written by planner train, for this mission")
    p.add_argument(
        "--fallback",
        choices=["none", *sorted(PLANNERS)],
        default=fallback,
        help="reference planner that decides while the fleet makes no progress (a policy flying in a circle), "
        "until the next new cell or delivery; none: the planner alone (docs/PLANNERS.md)",
    )


def _planner(args: argparse.Namespace, mission):
    """The planner a command flies, from its ``--method`` / ``--policy``; one-line errors."""
    from policies.registry import PlannerError, guarded, make_planner

    try:
        planner, info = make_planner(mission, args.method, args.policy, seed=args.seed)
        if args.command in ("evaluate", "export-plan"):  # the service wraps its own (ServiceOptions.fallback)
            planner = guarded(planner, mission, args.fallback, seed=args.seed)
        return planner, info
    except PlannerError as exc:
        raise CliError(str(exc)) from None


DEFAULT_ZENOH = "tcp/127.0.0.1:7447"
#: UAV 1's MAVLink port by default: PX4 SITL's first instance.
DEFAULT_BASE_PORT = 14580
#: `demo --base-port B` without --zenoh: zenoh on B + 900 (every port within 1,000 of B).
DEMO_ZENOH_OFFSET = 900


def _zenoh_endpoints(args: argparse.Namespace) -> list[str]:
    """The mission's zenoh endpoint (``--zenoh``; ``sim`` listens on it, ``serve`` connects to it),
    from the one flag every command shares, or from a deprecated alias (with a warning)."""
    if args.zenoh is not None:
        return [args.zenoh]
    legacy = getattr(args, "zenoh_legacy", None)
    if legacy is not None:
        flag = {"sim": "--zenoh-listen", "serve": "--zenoh-connect", "bridge": "--zenoh-connect"}[args.command]
        print(f"planner: warning: {flag} is deprecated; use --zenoh ENDPOINT", file=sys.stderr)
        return list(legacy)
    return [] if args.zenoh_config else [DEFAULT_ZENOH]


def _demo_endpoint(args: argparse.Namespace) -> str:
    """``demo`` runs both sides, so it needs one concrete endpoint (``--zenoh``, or the old ``--zenoh-port``)."""
    if args.zenoh is None and args.zenoh_port is not None:
        print("planner: warning: --zenoh-port is deprecated; use --zenoh ENDPOINT", file=sys.stderr)
        return f"tcp/127.0.0.1:{args.zenoh_port}"
    if args.zenoh:
        return args.zenoh
    base = getattr(args, "base_port", DEFAULT_BASE_PORT)
    # Away from PX4's ports the demo keeps to the band around its base (no port of zenoh's default)
    return DEFAULT_ZENOH if base == DEFAULT_BASE_PORT else f"tcp/127.0.0.1:{base + DEMO_ZENOH_OFFSET}"


def _signing(args: argparse.Namespace) -> str | None:
    """The MAVLink 2 signing passphrase: --signing-key, else the environment (so that it need not
    appear on a command line other users can read), else None (no signing)."""
    from sim_bridge.bus.mavlink import SIGNING_ENV

    p = getattr(args, "signing_key", None) or os.environ.get(SIGNING_ENV) or None
    if p is not None and len(p) < 8:
        raise CliError("a signing passphrase needs at least 8 characters")
    return p


def _signing_key(args: argparse.Namespace) -> bytes | None:
    from sim_bridge.bus.mavlink import signing_key

    p = _signing(args)
    return None if p is None else signing_key(p)


def _live_view(args: argparse.Namespace, mission):
    """The browser view of --web PORT (None without it), started; a taken port, or a tile URL
    that does not answer, is a usage error."""
    if args.web is None:
        if args.web_tiles:
            raise CliError("--web-tiles draws the live view's map: give --web PORT too")
        return None
    from planner.web import LiveView, WebError, check_tiles
    from sim_bridge.world.geo import Grid

    tiles = None
    if args.web_tiles:
        a = mission.area
        try:
            tiles = check_tiles(args.web_tiles, Grid.from_mission(mission).frame, a.cols * a.cell_m, a.rows * a.cell_m)
        except WebError as exc:
            raise CliError(str(exc)) from None
    try:
        view = LiveView(args.web, args.web_host, tiles=tiles).__enter__()
    except OSError as exc:
        raise CliError(f"cannot serve the live view on {args.web_host}:{args.web}: {exc.strerror or exc}") from None
    print(f"live view: {view.url}", file=sys.stderr, flush=True)
    return view


def _linger(view, stop) -> None:
    """After the mission, the live view stays up (the finished mission can still be looked at)
    until Ctrl-C."""
    if view is None or stop.is_set():
        return
    print(f"live view still at {view.url}: Ctrl-C to end", file=sys.stderr, flush=True)
    stop.wait()


def _stop_on_signals():
    """An Event set by Ctrl-C (SIGINT) or a service manager's SIGTERM: long-running commands stop
    cleanly (vehicles sent home, sessions closed) and exit 130."""
    import signal
    import threading

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def _setup_logging(args: argparse.Namespace) -> None:
    """The service's log on stderr, with levels: INFO (a status line per slot) by default,
    ``-q`` warnings only, ``-v`` debug (also the libraries' INFO)."""

    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("planner").setLevel(level)


def _add_log_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true", help="log warnings and errors only")
    g.add_argument("-v", "--verbose", action="store_true", help="log debug detail (every vehicle's move)")


class _Help(argparse.HelpFormatter):
    """Help that shows each flag's default (argparse's ArgumentDefaultsHelpFormatter, minus the
    meaningless 'default: None' and 'default: False')."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        d = action.default
        if "%(default)" in text or d is None or d is False or d == argparse.SUPPRESS or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def _key_prefix(text: str) -> str:
    """A zenoh key prefix: one or more '/'-separated chunks of letters, digits, '-' and '_' (no
    wildcards), so that it can neither match nor be matched by another mission's keys."""

    if not re.fullmatch(r"[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*", text):
        raise argparse.ArgumentTypeError(f"not a key prefix (chunks of letters, digits, - and _ joined by /): {text!r}")
    return text


def _port(text: str) -> int:
    v = _positive_int(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"not a port (1..65535): {v}")
    return v


#: Flags shared by several commands: one definition each, so each is validated the same way
#: everywhere (tests/test_cli_conventions.py checks that no command defines its own).
_SHARED: dict[str, dict] = {
    "--mission": {"metavar": "FILE", "help": "mission TOML file, or the name of a shipped one (e.g. paper-default)"},
    "--seed": {"type": _seed, "default": 0, "help": "random seed (episodes, users, fading)"},
    "--episodes": {"type": _positive_int, "help": "episodes"},
    "--eval-every": {"type": _nonneg_int, "help": "greedy evaluation period in training episodes (0: never)"},
    "--json": {"action": "store_true", "help": "print one JSON object on stdout (for scripts) instead of text"},
    "--out": {"metavar": "PATH", "help": "output folder"},
    "--speedup": {"type": _speedup, "help": "time warp (simulated seconds per wall-clock second)"},
    "--base-port": {
        "type": _port,
        "default": DEFAULT_BASE_PORT,
        "help": "UDP port of UAV 1's MAVLink (PX4 SITL: 14580); UAV i: +i-1. Away from 14580 every other port "
        "of the simulated vehicles (and demo's zenoh, without --zenoh) moves with it, to within 1000 of it "
        "(the clients from base + 700)",
    },
    "--firmware": {
        "choices": ["px4-sitl", "ardupilot-sitl", "mixed"],
        "help": "fly real autopilot firmware instead of the software vehicles: PX4 v1.14 SITL (SIH, real time only), "
        "ArduCopter 4.6 SITL, or alternating; free-running, at the launch spots (docs/AUTOPILOTS.md, 'Real firmware')",
    },
    "--sitl": {
        "metavar": "PATH",
        "help": "--firmware: the folder holding arducopter or PX4's run.sh (default: $HDWDRL_ARDUPILOT_SITL / "
        "$HDWDRL_PX4_SITL)",
    },
    "--autopilot": {
        "choices": ["px4", "ardupilot", "mixed"],
        "default": "px4",
        "help": "the simulated vehicles' autopilot personality (mixed: alternating PX4 and ArduCopter)",
    },
    "--signing-key": {
        "metavar": "PASSPHRASE",
        "help": "MAVLink 2 signing: vehicles refuse (and count) unsigned or wrongly signed frames, the service "
        "signs all it sends; the key is the passphrase's SHA-256 as MAVProxy's `signing setup` makes it "
        "(default: $PLANNER_SIGNING_KEY, or no signing)",
    },
    "--web": {"type": _port, "metavar": "PORT", "help": "serve a live view of the mission in the browser on this port"},
    "--web-host": {"default": "127.0.0.1", "help": "address of the live view (loopback: this machine only)"},
    "--web-tiles": {
        "metavar": "URL",
        "help": "the live view's map over these tiles, e.g. https://tile.openstreetmap.org/{z}/{x}/{y}.png "
        "(the browser fetches them; default: no tiles, nothing fetched)",
    },
    "--key-prefix": {
        "type": _key_prefix,
        "default": "hdw",
        "help": "zenoh key prefix of the mission's keys (PREFIX/MISSION/...): missions that share a zenoh "
        "network need distinct prefixes or mission names",
    },
    "--zenoh": {
        "metavar": "ENDPOINT",
        "help": f"the mission's zenoh endpoint: sim listens on it, serve connects to it, "
        f"demo does both (default {DEFAULT_ZENOH}, or the --zenoh-config file's endpoints)",
    },
    "--zenoh-config": {
        "metavar": "FILE",
        "help": "a zenoh JSON5 configuration file (router, TLS, ...) instead of "
        "the embedded defaults (peer mode, multicast scouting off)",
    },
}


def _add(p: argparse.ArgumentParser, flag: str, **override) -> None:
    """Add a shared flag; ``override`` may change its default, help or required, never its type."""
    assert "type" not in override, "a shared flag keeps its validation"
    p.add_argument(flag, **{**_SHARED[flag], **override})


def _add_zenoh_args(p: argparse.ArgumentParser, legacy: str, extra: str) -> None:
    """``--zenoh`` and ``--zenoh-config``, plus the command's two old flags: ``legacy`` (now an
    alias of ``--zenoh``) and ``extra`` (the other direction's endpoints, kept for old scripts)."""
    _add(p, "--zenoh")
    _add(p, "--zenoh-config")
    p.add_argument(legacy, dest="zenoh_legacy", nargs="*", metavar="ENDPOINT", help="deprecated: use --zenoh")
    verb = "listen on" if extra == "--zenoh-listen" else "connect to"
    p.add_argument(extra, nargs="*", metavar="ENDPOINT", default=[],
                   help=f"also {verb} these zenoh endpoints (deprecated: use --zenoh-config)")  # fmt: skip


def _add_executor_args(p: argparse.ArgumentParser, backend: str = "auto") -> None:
    """Where training runs go: --jobs, --backend, --ray-address (train's seeds, compare, sweep)."""
    p.add_argument("--jobs", type=_positive_int, default=2, help="runs in parallel (local Ray CPUs or processes)")
    p.add_argument(
        "--backend",
        choices=["auto", "ray", "pool"],
        default=backend,
        help="auto: Ray when installed (pip install '.[ray]'), else a process pool; the results are the same",
    )
    p.add_argument("--ray-address", metavar="ADDR", help="a running Ray cluster (ray://head:10001)")


def _demo_speedup(args: argparse.Namespace) -> float:
    """demo's and bench fidelity's time warp: as given, else 50 (software vehicles) or the firmware's."""
    if args.speedup is not None:
        return args.speedup
    if args.firmware:
        from sim_bridge.vehicles.firmware import default_speedup

        return default_speedup(args.firmware)
    return 50.0
