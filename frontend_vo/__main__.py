"""``python -m singlelink.frontend_vo``: see :mod:`frontend_vo.cli`."""

from .cli import main

raise SystemExit(main())
