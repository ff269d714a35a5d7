"""``python -m benchmarks.sample_efficiency``: the study's first name, kept as an alias.

The study is :mod:`benchmarks.study.sample_efficiency` (``benchmarks/study/README.md``); this module runs its
``main`` and forwards any other name to it (or to :mod:`benchmarks.study.arguments`, its command line), so that
commands and scripts written for the old path work unchanged.
"""

from __future__ import annotations

import sys
from typing import Any

from benchmarks.study import arguments as _arguments
from benchmarks.study import sample_efficiency as _study
from benchmarks.study.sample_efficiency import main


def __getattr__(name: str) -> Any:
    """The study module's ``name`` (``benchmarks.sample_efficiency.write_report`` etc. as before the move), or its
    command line's (``RUNS``, ``parse_args``)."""
    return getattr(_study, name) if hasattr(_study, name) else getattr(_arguments, name)


__all__ = ["main"]

if __name__ == "__main__":
    sys.exit(main())
