"""What a user loads and calls: `from_pretrained(path)` returns the right policy for a checkpoint."""

from .base import Policy, from_pretrained

__all__ = ["Policy", "from_pretrained"]
