"""`mwm version`: the package, JAX and backend versions."""


def register(sub):
    p = sub.add_parser("version", help="print mwmjax, JAX and backend versions")
    p.set_defaults(func=run)


def run(args):
    import jax
    import numpy as np

    from mwmjax import __version__

    print(f"mwmjax {__version__}")
    print(f"jax {jax.__version__}, numpy {np.__version__}")
    print(f"backend {jax.default_backend()}: {', '.join(str(d) for d in jax.devices())}")
    return 0
