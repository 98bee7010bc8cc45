"""Helpers that both model packages (`specialist/`, `generalist/`) and the policies share: image
tensors and the frozen text encoder. Nothing here imports another robodual package."""

from .images import images_to_tensor
from .text import TextEmbedder, default_text_model_path

__all__ = ["TextEmbedder", "default_text_model_path", "images_to_tensor"]
