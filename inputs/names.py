"""Names the user gives that become file names and DB keys (a lot id): plain names, never paths."""

from __future__ import annotations

import re

#: A lot id: it names files (out/logs/<cell>-<lot>.jsonl) and DB rows, so it is a plain name, never a path.
LOT_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
