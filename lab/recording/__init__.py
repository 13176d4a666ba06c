"""Recording runs to a folder (append-only, crash-readable) and replaying them."""

from lab.recording.reader import RunReader
from lab.recording.recorder import Recorder

__all__ = ["Recorder", "RunReader"]
