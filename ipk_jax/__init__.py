"""ipk-jax: reinforcement learning of a tendon-driven continuum robot with inexplicit prior knowledge.

    import ipk_jax
    run_dir, policy = ipk_jax.train("gym", {"env": "Pendulum-v1", "train.epochs": 1})
    policy = ipk_jax.load(run_dir)

Importing the package is cheap: `train` and `load` import JAX and the trainers when first used
(`ipk_jax.train` is the command-line module, callable as the API's `train`; see ipk_jax/api.py).
"""

__version__ = "0.1.0"
__all__ = ["load", "train"]


def load(run_dir, policy: str = "fused"):
    """The trained policy of a run directory (see `ipk_jax.api.load`)."""
    from ipk_jax import api

    return api.load(run_dir, policy=policy)


def __getattr__(name):
    if name == "train":  # the submodule, imported on first use; calling it calls ipk_jax.api.train
        import importlib

        return importlib.import_module("ipk_jax.train")
    raise AttributeError(f"module 'ipk_jax' has no attribute {name!r}")
