"""mwmjax: Mobile World Models (MWM, extending Meta's NWM) in pure JAX."""

__version__ = "0.1.0"
