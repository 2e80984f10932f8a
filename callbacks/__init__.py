"""Lightning callbacks of ma2t-pl."""

from callbacks.dwaa import DWAA

__all__ = ["DWAA"]
