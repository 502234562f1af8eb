"""Companion-computer application: image-based disturbance observer on a PX4 vehicle."""

__version__ = "0.1.0"
