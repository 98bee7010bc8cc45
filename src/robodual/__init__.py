"""robodual: a slow vision-language-action generalist guiding a fast diffusion-transformer specialist."""

__version__ = "0.1.0"
