"""Progress bars: live on a terminal, one line every 30 s in a log file (CI, nohup)."""

from __future__ import annotations

import sys
from typing import Any


def progress_bar(total: int, desc: str, initial: int = 0) -> Any:
    from tqdm.auto import tqdm
    interactive = sys.stderr.isatty()
    return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True,
                mininterval=0.1 if interactive else 30.0)
