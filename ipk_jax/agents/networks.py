"""Flax networks for SAC: MLP trunk, Gaussian actor head, twin Q critic.

Activations are named by string so configs stay plain, hashable data.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu,
    "tanh": nn.tanh,
    "elu": nn.elu,
    "gelu": nn.gelu,
    "silu": nn.silu,
}

INITS = ("lecun", "torch")

LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0


def dense(width: int, init: str, fan_in: int, name: str) -> nn.Dense:
    """A dense layer initialised as flax does ("lecun": normal kernels of variance 1/fan_in, zero
    bias) or as PyTorch's nn.Linear ("torch": kernel and bias uniform in ±1/√fan_in, a third of the
    variance), which Stable-Baselines3's SAC uses."""
    if init == "lecun":
        return nn.Dense(width, name=name)
    bound = 1.0 / fan_in**0.5
    return nn.Dense(
        width,
        name=name,
        kernel_init=nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform"),
        bias_init=lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound, bound),
    )


def get_activation(name: str, field: str = "activation") -> Callable[[jax.Array], jax.Array]:
    """Activation function by name; ValueError names the config field and the choices."""
    try:
        return ACTIVATIONS[name]
    except (KeyError, TypeError):
        raise ValueError(f"{field} must be one of {sorted(ACTIVATIONS)}, got {name!r}") from None


class MLP(nn.Module):
    """Dense layers with an activation between them and a linear output layer."""

    hidden: Sequence[int]
    out_size: int
    activation: str = "relu"
    layer_norm: bool = False  # LayerNorm before each hidden activation (DroQ, RLPD critics)
    weight_init: str = "lecun"  # see `dense`

    @nn.compact
    def __call__(self, x: jax.Array, norm_on: jax.Array | None = None) -> jax.Array:
        """`norm_on` (a traced bool) switches the LayerNorm layers off where False, so networks that
        differ only in LayerNorm run as one program (`ipk_jax.family`); None: on where present."""
        act = get_activation(self.activation)
        for i, width in enumerate(self.hidden):
            x = dense(width, self.weight_init, x.shape[-1], f"hidden_{i}")(x)
            if self.layer_norm:
                normed = nn.LayerNorm(name=f"norm_{i}")(x)
                x = normed if norm_on is None else jnp.where(norm_on, normed, x)
            x = act(x)
        return dense(self.out_size, self.weight_init, x.shape[-1], "out")(x)


class GaussianActor(nn.Module):
    """Diagonal Gaussian over the pre-tanh action: returns ``(mean, std)``.

    The log-std is clipped so that std stays in a numerically safe range
    (exp(-20) .. exp(2)); the tanh squashing is applied by the caller, because
    the fusion controller fuses this Gaussian with another before the tanh.
    """

    hidden: Sequence[int]
    action_size: int
    activation: str = "relu"
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX
    weight_init: str = "lecun"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_size, self.activation, weight_init=self.weight_init, name="trunk")(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = jnp.clip(log_std, self.log_std_min, self.log_std_max)
        return mean, jnp.exp(log_std)


class QNetwork(nn.Module):
    """Single Q(s, a) critic on the concatenated observation and action."""

    hidden: Sequence[int]
    activation: str = "relu"
    layer_norm: bool = False
    weight_init: str = "lecun"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, norm_on: jax.Array | None = None) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden, 1, self.activation, self.layer_norm, self.weight_init, name="mlp")(x, norm_on)[..., 0]


class TwinQ(nn.Module):
    """Two independently initialised critics in one module, output shape ``(2, *batch)``.

    ``nn.vmap`` stacks the two parameter sets on a leading axis, so both
    critics run as one batched computation.
    """

    hidden: Sequence[int]
    activation: str = "relu"
    num_critics: int = 2
    layer_norm: bool = False
    weight_init: str = "lecun"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, norm_on: jax.Array | None = None) -> jax.Array:
        ensemble = nn.vmap(
            QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return ensemble(self.hidden, self.activation, self.layer_norm, self.weight_init, name="critics")(
            obs, action, norm_on
        )
