"""The ``prismad`` command line.

Each subcommand lives in the module that owns its work and exposes ``register(subparsers)``;
this file only assembles them and turns a user's mistake into one clear line and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from prismad.errors import UserError

# (module, attribute) providing ``register(subparsers)`` for each subcommand group, and the
# subcommands it adds (so a missing optional extra gets a clear message, not "invalid choice").
_SUBCOMMANDS = [
    ("prismad.commands.params", "register", ("params",)),
    ("prismad.data.cli", "register", ("data",)),
    ("prismad.commands.train", "register", ("train",)),
    ("prismad.commands.eval", "register", ("eval",)),
    ("prismad.commands.demo", "register", ("demo",)),
    ("export.cli", "register", ("export",)),
    ("serving.cli", "register", ("serve",)),
    ("prismad.commands.closed_loop", "register", ("closed-loop",)),
    ("benchmarks.cli", "register", ("bench",)),
]
_EXTRA_OF = {"torch": "torch", "onnx": "onnx", "onnxruntime": "onnx", "fastapi": "serve",
             "uvicorn": "serve", "matplotlib": "plot", "nuscenes": "nuscenes"}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, like every other user error
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="prismad", description="PrismAD: semantic mixture-of-planners for driving")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for module, attr, names in _SUBCOMMANDS:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:  # an optional extra is missing
            if exc.name and exc.name.startswith(("prismad", "export", "serving", "benchmarks")):
                raise
            missing = (exc.name or "?").split(".")[0]
            extra = _EXTRA_OF.get(missing, missing)
            for name in names:
                p = sub.add_parser(name, help=f"(needs the '{extra}' extra)", add_help=False)
                p.set_defaults(func=_needs_extra(name, missing, extra))
                p.add_argument("rest", nargs=argparse.REMAINDER)
            continue
        getattr(mod, attr)(sub)
    return parser


def _needs_extra(command: str, missing: str, extra: str):
    def run(_args):
        raise UserError(f"needs the optional dependency {missing!r}: pip install 'prismad[{extra}]'")
    return run


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except (UserError, FileNotFoundError, ValueError) as exc:
        msg = str(exc) if not isinstance(exc, FileNotFoundError) or not exc.filename else (
            f"no such file: {exc.filename}")
        print(f"prismad {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"prismad {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
