"""Progress bars (tqdm) that stay quiet when disabled or when output is not a terminal in CI."""

from __future__ import annotations

import os
import sys


def progress(total: int | None = None, desc: str = "", enabled: bool = True, unit: str = "unit", initial: int = 0):
    """A bar over ``total`` steps, ``initial`` of them done before (a resumed pass)."""
    from tqdm.auto import tqdm

    disable = not enabled or (os.environ.get("CI") == "true" and not sys.stderr.isatty())
    return tqdm(total=total, desc=desc, unit=unit, disable=disable, dynamic_ncols=True, leave=True, initial=initial)
