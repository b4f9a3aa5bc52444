"""The application layer, the only one that reaches across every other: the `tt1d`
commands (one module or package each, registered by `cli.py`), the configuration file's
schema (`config.py`), the composition root (`wiring.py`), the rendered-camera path
(`rendered.py`), figures (`plots.py`) and the one `UsageError` (`usage.py`)."""
