"""propvent's ground floor: configuration and resources, the wire format, Zenoh sessions and shared
constants. Everything else imports from here; nothing here imports from chain, plant_sim, monitor,
training or the propvent applications."""

__version__ = "0.1.0"   # the package version (pyproject reads it; propvent --version prints it)
