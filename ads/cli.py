"""The ``ads`` command line: one dispatcher, one module per subcommand.

Each subcommand lives in ``ads/commands/<name>.py`` and exposes

* ``HELP``: a one-line summary,
* ``add_arguments(parser)``: declares its options (cheap: no heavy imports at module level),
* ``run(args) -> int``: does the work; heavy imports (Rerun, matplotlib, drivers) go inside.

The command modules are the shell around the pure core: they are the only place in ``ads``
besides :mod:`ads.flight` that may import ``drivers``, ``ground`` or ``replay`` (lazily).
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> module under ads.commands; the order is the order of ``ads --help``.
COMMANDS: dict[str, str] = {
    "demo": "demo",
    "simulate": "simulate",
    "estimate": "estimate",
    "study": "study",
    "sim": "sim",
    "fly": "fly",
    "ground": "ground",
    "replay": "replay",
    "dialect": "dialect",
    "tune": "tune",
}


def _load(module: str):
    try:
        return importlib.import_module(f"ads.commands.{module}")
    except ModuleNotFoundError as exc:
        if exc.name == f"ads.commands.{module}":
            return None  # not built yet: the subcommand is simply absent
        raise


def build_parser() -> argparse.ArgumentParser:
    from ads import __version__

    parser = argparse.ArgumentParser(
        prog="ads",
        description="CubeSat attitude determination: simulate, estimate, fly, record, replay, study.",
    )
    parser.add_argument("--version", action="version", version=f"cubesat-ads {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        mod = _load(module)
        if mod is None:
            continue
        p = sub.add_parser(name, help=mod.HELP, description=(mod.__doc__ or mod.HELP).strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
