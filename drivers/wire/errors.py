"""The one error of every prex-wire 1 decoder: a message that is counted and dropped."""

from __future__ import annotations


class WireError(ValueError):
    """A message that does not follow prex-wire 1.

    Parameters
    ----------
    reason : str
        Short fixed drop reason from docs/protocol.md ("bad magic", "unknown version",
        "truncated", "shape mismatch", "dtype", "extra frames", ...); used as the ledger key.
    detail : str, optional
        Human-readable detail for logs.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)
