"""The generalist: an autoregressive VLA whose actions are tokens (OpenVLA's scheme)."""
