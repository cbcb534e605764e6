"""Package data: models/ ships inside the wheel as `propvent.core.models` (see pyproject.toml and
core/config.py, the one resolver): the default model and its manifest."""
