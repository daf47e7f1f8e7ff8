"""The `jlaw` command: argument parsing and printing only; the work lives in the library."""

from __future__ import annotations

import argparse
import sys

from jlaw_gtsam.errors import JlawError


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
    except JlawError as exc:
        if args.debug:
            raise
        print(f"jlaw {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jlaw {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
