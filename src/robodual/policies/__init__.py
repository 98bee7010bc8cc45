"""What a user loads and calls: `from_pretrained(path)` returns the right policy for a checkpoint."""

from .base import Policy, from_pretrained
from .pretrained import PreTrainedPolicy, resolve_policy_dir

__all__ = ["Policy", "PreTrainedPolicy", "from_pretrained", "resolve_policy_dir"]
