"""propvent: real-time identification and prediction of propeller ventilation."""
from propvent.core import __version__

__all__ = ["__version__"]
