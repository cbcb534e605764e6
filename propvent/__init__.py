"""propvent: real-time identification and prediction of propeller ventilation."""
__version__ = "0.1.0"
