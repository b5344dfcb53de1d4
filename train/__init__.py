"""The training loop and ``python -m train``."""
