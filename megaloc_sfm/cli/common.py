"""What every entry point shares: logging set-up, the --weights option, error handling."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from ..errors import UserError

logger = logging.getLogger("megaloc_sfm")


class EmptyValueError(UserError):
    """An option given an empty string (``--images ""``): refused while the command line is
    parsed, before any work (exit status 2, as argparse's own refusals)."""

    exit_code = 2


def nonempty(option: str, what: str, convert: Callable[[str], Any] = str) -> Callable[[str], Any]:
    """An argparse ``type=`` refusing an empty value, which a path would read as ``.``.

    ``megaloc-extract --images ""`` then stops with ``--images is empty: give a folder``
    instead of describing the working directory; other values become ``convert(text)``.
    """

    def parse(text: str) -> Any:
        if not text.strip():
            raise EmptyValueError(f"{option} is empty: give {what}")
        return convert(text)

    parse.__name__ = getattr(convert, "__name__", "value")  # argparse's "invalid X value"
    return parse


def add_common_args(parser: argparse.ArgumentParser, weights: bool = True) -> None:
    """Add ``--weights`` (when the command runs the model) and ``-v/--verbose``."""
    if weights:
        parser.add_argument(
            "--weights",
            default=None,
            type=nonempty("--weights", "a checkpoint file, or leave the option out"),
            help="MegaLoc checkpoint (.safetensors, .pt/.pth/.ckpt). Default: $MEGALOC_WEIGHTS, "
            "then the Hugging Face hub (gberton/MegaLoc, model.safetensors).",
        )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def add_set_arg(parser: argparse.ArgumentParser, example: str, what: str = "config") -> None:
    """``--set KEY=VALUE ...``, repeatable (``--set a=1 --set b=2`` keeps both)."""
    parser.add_argument(
        "--set",
        nargs="*",
        action="extend",
        default=[],
        metavar="KEY=VALUE",
        help=f"{what} overrides, e.g. {example} (may be repeated)",
    )


# Libraries that log chatter at INFO/DEBUG (faiss's loader lists the CPU variants it tried).
QUIET_LOGGERS = ("faiss", "h5py", "PIL", "matplotlib", "urllib3", "httpx", "filelock", "fsspec")


_hf_verbosity: str | None = None
"""The HF_HUB_VERBOSITY :func:`setup_logging` set last (None: none, or the user's own)."""


def setup_logging(verbose: bool = False) -> None:
    """The only place that configures log handlers (library code never does).

    Our own loggers log at INFO (DEBUG with ``-v``); third-party ones at WARNING
    (INFO with ``-v``), so that their chatter does not read like failures.
    """
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="[%(asctime)s %(name)s %(levelname)s] %(message)s",
        datefmt="%H:%M:%S",
    )
    for name in QUIET_LOGGERS:
        logging.getLogger(name).setLevel(logging.INFO if verbose else logging.WARNING)
    # huggingface_hub sets its own level (and handler) when imported, from HF_HUB_VERBOSITY:
    # offline, its retries would print each warning twice, a dozen times, before our one line.
    # A value the user set is kept; one an earlier call set follows this call's verbose.
    global _hf_verbosity
    if os.environ.get("HF_HUB_VERBOSITY") in (None, _hf_verbosity):
        _hf_verbosity = os.environ["HF_HUB_VERBOSITY"] = "info" if verbose else "error"
    if "huggingface_hub" in sys.modules:  # imported already: its level is set
        level = os.environ["HF_HUB_VERBOSITY"].upper()
        logging.getLogger("huggingface_hub").setLevel(getattr(logging, level, logging.ERROR))


def _parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    try:  # positional lists may be split by options (``a.h5 --atol 1e-4 b.h5``, overrides)
        return parser.parse_intermixed_args(argv)
    except TypeError:  # parsers with sub-commands cannot be parsed intermixed
        return parser.parse_args(argv)


def run(
    parser: argparse.ArgumentParser,
    body: Callable[[argparse.Namespace], int | None],
    argv: Sequence[str] | None = None,
) -> int:
    """Parse ``argv``, set up logging and call ``body(args)``.

    A :class:`UserError` (also one raised while parsing, as for an empty path: see
    :func:`nonempty`) is printed as one line on stderr and becomes the exit
    status (``exit_code``, 2 for weights problems); Ctrl-C exits 130; an OSError
    (a path that cannot be written, a full disk) is printed as one line, exit 1.
    """
    try:
        args = _parse(parser, argv)
    except UserError as err:  # an empty --images "" (see nonempty)
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return err.exit_code
    setup_logging(getattr(args, "verbose", False))
    try:
        code = body(args)
    except UserError as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except OSError as err:  # a file system fault: a folder that cannot be written, disk full
        logging.getLogger(__name__).debug("traceback of the error below", exc_info=True)
        where = f" ({err.filename})" if err.filename else ""
        print(
            f"{parser.prog}: error: {err.strerror or err}{where}; check that the path exists "
            "and can be written, and that the disk has room (--verbose shows the traceback)",
            file=sys.stderr,
        )
        return 1
    return int(code or 0)
