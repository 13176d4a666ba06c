"""Progress reporting from long lab work: a plain callback, so library code stays UI-free."""

from __future__ import annotations

from collections.abc import Callable

# progress(done, total, label): called after each step of a long loop.
Progress = Callable[[int, int, str], None]
