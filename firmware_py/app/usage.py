"""`UsageError`: what a `tt1d` command raises for input it cannot use (exit code 2)."""

from __future__ import annotations


class UsageError(ValueError):
    """Bad command-line, scenario or configuration input (exit code 2)."""
