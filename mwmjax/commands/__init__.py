"""Sub-commands of the `mwm` CLI, one module each (see mwmjax/cli.py)."""
