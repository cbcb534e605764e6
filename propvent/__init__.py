"""propvent: real-time identification and prediction of propeller ventilation."""
from core import __version__

__all__ = ["__version__"]
