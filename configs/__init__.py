"""Package data: configs/ ships inside the wheel as `propvent.core.configs` (see pyproject.toml and
core/config.py, the one resolver). Every parameter with its unit and source."""
