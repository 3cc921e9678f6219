"""Operations in one compiled SAC update (XLA's optimised entry computation: fusions, dots, copies),
with the optimisers as `ipk_jax` builds them (Adam on the raveled parameters, `optax.flatten`) and
with a plain per-array Adam, in the same process. On a GPU each top-level fusion or dot is about one
kernel launch; on the CPU the count is a proxy for that.

  python benchmarks/sac_update_hlo.py [--layer-norm] [--out sac_update_hlo.json]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import re

import jax
import jax.numpy as jnp
import optax

from ipk_jax.agents.base import Transition
from ipk_jax.agents.sac import equations as sac_lib


@dataclasses.dataclass(frozen=True)
class PerArrayAdam(sac_lib.SAC):
    """The SAC spec with one Adam step per parameter array (the optimisers before optax.flatten)."""

    @property
    def actor_optimizer(self):
        return optax.adam(self.config.actor_lr)

    @property
    def critic_optimizer(self):
        return optax.adam(self.config.critic_lr)


def count(sac: sac_lib.SAC, batch_size: int) -> dict:
    state = sac_lib.init(sac, jax.random.key(0), 1)
    obs, act = jnp.zeros((batch_size, sac.obs_size)), jnp.zeros((batch_size, sac.action_size))
    batch = Transition(obs, act, jnp.zeros(batch_size), obs, jnp.zeros(batch_size))
    text = jax.jit(lambda s, k: sac_lib.update(sac, s, batch, k)).lower(state, jax.random.key(1)).compile().as_text()
    entry = text[text.index("ENTRY") :]
    entry = entry[: entry.index("\n}\n")]
    kinds = collections.Counter(
        m.group(1) for line in entry.split("\n")[1:] if (m := re.search(r"= \S+ ([\w-]+)\(", line))
    )
    ops = {
        k: n for k, n in kinds.items() if k not in ("parameter", "constant", "get-tuple-element", "tuple", "bitcast")
    }
    return {"ops": sum(ops.values()), "by_kind": dict(kinds.most_common())}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--layer-norm", action="store_true", help="LayerNorm critics (IPK-MBPO's and MBPO's)")
    p.add_argument("--out", default="sac_update_hlo.json")
    args = p.parse_args()
    config = sac_lib.SACConfig(critic_layer_norm=args.layer_norm)
    rows = {
        "flattened_adam": count(sac_lib.SAC(config, 7, 4), config.batch_size),
        "per_array_adam": count(PerArrayAdam(config, 7, 4), config.batch_size),
    }
    meta = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "layer_norm": args.layer_norm}
    with open(args.out, "w") as f:
        json.dump({"meta": meta, "rows": rows}, f, indent=2)
    for name, row in rows.items():
        print(f"{name:16s} {row['ops']:5d} operations  fusions {row['by_kind'].get('fusion', 0)}")
    print(f"ratio {rows['flattened_adam']['ops'] / rows['per_array_adam']['ops']:.2f}")


if __name__ == "__main__":
    main()
