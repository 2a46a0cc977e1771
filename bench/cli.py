"""The benches' shared command line: ``--help`` runs nothing, files are written only with
``--write``.

Every bench builds its parser with :func:`bench_parser`, writes its results with
:func:`write_result` (figures with :func:`save_figure`) and shows its main loop with
:func:`progress`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

from tqdm import tqdm

T = TypeVar("T")


class _Defaults(argparse.ArgumentDefaultsHelpFormatter):
    """The defaults in the help, but not an unset one (None) nor a flag's (False)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


def bench_parser(doc: str | None) -> argparse.ArgumentParser:
    """A parser described by the first paragraph of ``doc`` (the bench's module docstring), with
    the defaults in the help and ``--write``."""
    main = sys.modules.get("__main__")
    name = getattr(getattr(main, "__spec__", None), "name", "") or ""
    parser = argparse.ArgumentParser(
        prog=f"python -m {name}" if name.startswith("bench.") else None,
        description=" ".join((doc or "").strip().split("\n\n")[0].split()),
        formatter_class=_Defaults,
    )
    parser.add_argument(
        "--write",
        action="store_true",
        help="write the results (bench/results/, figures); without it they are printed only",
    )
    return parser


def write_result(path: str | Path, text: str, write: bool, echo: bool = True) -> None:
    """Print ``text`` (if ``echo``) and, only if ``write``, write it to ``path``."""
    path = Path(path)
    if echo:
        print(text.rstrip("\n"), flush=True)
    if write:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}", file=sys.stderr)
    else:
        print(f"not written: {path} (pass --write)", file=sys.stderr)


def save_figure(fig: Any, path: str | Path, write: bool, **kwargs: Any) -> None:
    """``fig.savefig(path, **kwargs)`` only if ``write``."""
    if write:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, **kwargs)
        print(f"wrote {path}", file=sys.stderr)
    else:
        print(f"not written: {path} (pass --write)", file=sys.stderr)


def progress(iterable: Iterable[T], **kwargs: Any) -> Iterator[T]:
    """A tqdm bar on stderr over ``iterable``, shown only on a terminal."""
    return iter(tqdm(iterable, file=sys.stderr, disable=None, dynamic_ncols=True, **kwargs))
