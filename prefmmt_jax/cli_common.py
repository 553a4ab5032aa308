"""The one command-line convention of the package's CLIs (``prefmmt-train-reward``,
``prefmmt-datasets``, ``prefmmt-table1``, ``prefmmt-fetch-labels``, ...).

- Flags are written with underscores (``--model_type``, PT's style); the dashed spelling
  (``--model-type``) is accepted as an alias of every such flag.
- A list is given either comma-separated or space-separated: ``--seeds 0,1,2`` = ``--seeds 0 1 2``.
- The cache of generated data is ``--cache_dir`` (default ``$PREFMMT_DATA`` or ``~/.cache/prefmmt_jax``).
- ``--help`` shows every default.
- A bad argument value or a ``PrefMMTInputError`` is printed as ONE stderr line,
  ``<prog>: error: <message>``, and the exit code is 2; never a traceback.

A new CLI adopts it with::

    from prefmmt_jax import cli_common as cli

    def build_parser():
        p = cli.Parser("prefmmt-label", description=__doc__)
        p.add_argument("--tasks", **cli.list_arg(str), default=None, help="tasks to label")
        p.add_argument("--fast", **cli.bool_arg(), default=False, help="...")
        cli.add_cache_dir(p)
        return p

    def run(args): ...                      # raises PrefMMTInputError on bad input

    def main(argv=None) -> int:
        return cli.run_main(build_parser(), run, argv)
"""
from __future__ import annotations

import argparse
import sys
from typing import Any, Callable, Sequence

from prefmmt_jax.errors import PrefMMTInputError

EXIT_USAGE = 2
CACHE_DIR_HELP = "cache of generated data; None: $PREFMMT_DATA or ~/.cache/prefmmt_jax"


def one_line(text: Any) -> str:
    """``text`` with every run of whitespace (newlines included) folded into one space."""
    return " ".join(str(text).split())


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the description's layout and appends ``(default: ...)`` to every optional flag's help."""

    def _get_help_string(self, action):
        if action.required:
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with the convention above built in."""

    def __init__(self, prog: str, description: str | None = None, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(prog=prog, description=description, **kwargs)

    def add_argument(self, *names, **kwargs):
        spelled = list(names)
        for name in names:
            if name.startswith("--") and "_" in name[2:] and "." not in name:
                alias = "--" + name[2:].replace("_", "-")
                if alias not in spelled:
                    spelled.append(alias)
        if kwargs.get("help") is None:
            kwargs["help"] = " "  # argparse shows the default only after a help string
        return super().add_argument(*spelled, **kwargs)

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {one_line(message)}\n")


def str2bool(text: str) -> bool:
    """PT-style boolean values: True/False, true/false, 1/0, yes/no."""
    value = str(text).strip().lower()
    if value in ("true", "1", "yes", "y", "t"):
        return True
    if value in ("false", "0", "no", "n", "f"):
        return False
    raise argparse.ArgumentTypeError(f"invalid boolean {text!r} (expected True or False)")


def bool_arg() -> dict:
    """Keyword arguments of a switch that takes ``--flag``, ``--flag True`` and ``--flag False``."""
    return {"nargs": "?", "const": True, "type": str2bool, "metavar": "BOOL"}


class _ListAction(argparse.Action):
    """Joins ``--x a,b c`` into the tuple ``('a', 'b', 'c')``."""

    def __call__(self, parser, namespace, values, option_string=None):
        items: list = []
        for value in values:
            items.extend(value)
        if not items:
            parser.error(f"argument {option_string}: expected at least one value")
        setattr(namespace, self.dest, tuple(items))


def _list_item(kind: Callable, name: str) -> Callable:
    def parse(text: str) -> list:
        out = []
        for part in str(text).split(","):
            part = part.strip()
            if not part:
                continue
            try:
                out.append(kind(part))
            except ValueError:
                raise argparse.ArgumentTypeError(f"invalid {name} value {part!r}") from None
        return out
    parse.__name__ = name
    return parse


def list_arg(kind: Callable = str, name: str | None = None) -> dict:
    """Keyword arguments of a list flag: comma- or space-separated items of type ``kind``."""
    name = name or getattr(kind, "__name__", "list")
    return {"nargs": "+", "type": _list_item(kind, name), "action": _ListAction, "metavar": name.upper()}


def add_cache_dir(parser: argparse.ArgumentParser, *aliases: str) -> None:
    """``--cache_dir`` (plus hidden ``aliases`` kept for older command lines)."""
    parser.add_argument("--cache_dir", default=None, help=CACHE_DIR_HELP)
    for alias in aliases:
        argparse.ArgumentParser.add_argument(parser, alias, dest="cache_dir", default=None,
                                             help=argparse.SUPPRESS)


def add_logger(parser: argparse.ArgumentParser) -> None:
    """``--logger`` / ``--wandb_project`` of ``prefmmt_jax.tracking``."""
    from prefmmt_jax.tracking import BACKENDS
    parser.add_argument("--logger", choices=BACKENDS, default="csv",
                        help="where evaluations go besides metrics.csv: tensorboard = offline event files "
                             "under <run dir>/tensorboard; wandb = Weights & Biases (needs wandb installed)")
    parser.add_argument("--wandb_project", default="prefmmt_jax", help="W&B project (with --logger wandb)")


def report_error(prog: str, error: BaseException | str) -> int:
    """Print ``<prog>: error: <one line>`` to stderr; return the usage exit code."""
    print(f"{prog}: error: {one_line(error)}", file=sys.stderr, flush=True)
    return EXIT_USAGE


def run_main(parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], Any],
             argv: Sequence[str] | None = None,
             input_errors: tuple[type[BaseException], ...] = ()) -> int:
    """Parse ``argv``, call ``run(args)``; input errors become one stderr line and exit code 2.

    ``run`` may return an int exit code (None means 0). ``input_errors`` adds exception types of
    the CLI's own that mean bad input (e.g. a download error), handled like ``PrefMMTInputError``.
    """
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:            # --help (0) or an argparse error (already one line, 2)
        return int(exc.code or 0)
    try:
        code = run(args)
    except (PrefMMTInputError,) + tuple(input_errors) as exc:
        return report_error(parser.prog, exc)
    return 0 if code is None else int(code)
