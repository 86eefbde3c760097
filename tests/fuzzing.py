"""How many examples the property-based fuzz tests run (imported by name: no package here).

CI runs the defaults written in each test (a few thousand cases in all, well under 20 s).
A soak run asks for more: ``FFLOOP_FUZZ_EXAMPLES=100000 pytest tests/test_commands.py -k Fuzz``
runs that many examples in every fuzz test that uses ``examples``.
"""

from __future__ import annotations

import os

ENV = "FFLOOP_FUZZ_EXAMPLES"


def examples(default: int) -> int:
    """``$FFLOOP_FUZZ_EXAMPLES`` if set (a positive integer), else ``default``."""
    text = os.environ.get(ENV, "").strip()
    if not text:
        return default
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{ENV} must be a positive integer, got {text!r}") from None
    if value < 1:
        raise ValueError(f"{ENV} must be a positive integer, got {text!r}")
    return value
