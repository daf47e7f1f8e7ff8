"""The `jlaw` command: argument parsing and printing only; the work lives in the library."""

from __future__ import annotations

import argparse
import sys

from jlaw_gtsam.core.errors import JlawError


def _command_modules():
    """Every module in jlaw_gtsam.commands with a ``register(subparsers)`` function, by name."""
    import importlib
    import pkgutil

    import jlaw_gtsam.commands as pkg

    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            module = importlib.import_module(f"{pkg.__name__}.{info.name}")
            if hasattr(module, "register"):
                yield module


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jlaw",
        description="J-LAW on GTSAM: joint pose / latent world-model factor graphs.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in _command_modules():
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except (JlawError, OSError) as exc:  # bad input, or a file that cannot be read or written
        if args.debug:
            raise
        msg = str(exc) if isinstance(exc, JlawError) else f"{exc.strerror or exc}: {exc.filename or ''}".strip()
        print(f"jlaw {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jlaw {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a bug of ours: one line, the traceback with --debug
        if args.debug:
            raise
        print(
            f"jlaw {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(run again with --debug for the traceback, and please report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
