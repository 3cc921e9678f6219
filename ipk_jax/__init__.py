"""ipk-jax: reinforcement learning of a tendon-driven continuum robot with inexplicit prior knowledge."""

__version__ = "0.1.0"
