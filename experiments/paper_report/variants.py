"""The variants of the comparison: their order, labels, colours and line styles, and which of them
the tables and figures set against each other."""

from __future__ import annotations

import zlib

MODES = {"tracking": "Mode I", "distance": "Mode II"}
# Variant (directory) order in tables; unknown variants follow, sorted. "<variant>.actor" is an IPK
# variant's learned actor alone (its eval_actor_* columns), "<variant>.prior" its prior as executed
# inside that run (eval_prior_*).
ORDER = (
    "basic",
    "prior",
    "sac",
    "sac_te4",
    "sac_matched",
    "sac_matched_te4",
    "mbpo",
    "mbpo_te4",
    "mbpo_matched",
    "mbpo_matched_te4",
    "pilco",
    "ipk",
    "ipk.actor",
    "ipk.prior",
    "ipk_te4",
    "ipk_te4.actor",
    "ipk_te4.prior",
    "ipk_stored",
    "ipk_stored.actor",
    "ipk_zeta1",
    "ipk_zeta1.actor",
    "ipk_mbpo_rollouts",
    "ipk_mbpo_rollouts.actor",
    "ipk_actor_rollouts",
    "ipk_actor_rollouts.actor",
)
LABELS = {
    "basic": "basic controller",
    "prior": "prior as executed",
    "sac": "SAC (H̄=−2)",
    "sac_te4": "SAC (H̄=−4)",
    "sac_matched": "SAC matched (H̄=−2)",
    "sac_matched_te4": "SAC matched (H̄=−4)",
    "mbpo": "MBPO (H̄=−2)",
    "mbpo_te4": "MBPO (H̄=−4)",
    "mbpo_matched": "MBPO matched (H̄=−2)",
    "mbpo_matched_te4": "MBPO matched (H̄=−4)",
    "pilco": "PILCO",
    "ipk": "IPK-MBPO",
    "ipk.actor": "IPK-MBPO actor alone",
    "ipk.prior": "prior inside the IPK-MBPO run",
    "ipk_te4": "IPK-MBPO (H̄=−4)",
    "ipk_te4.actor": "IPK-MBPO (H̄=−4) actor alone",
    "ipk_stored": "IPK-MBPO (stored KL)",
    "ipk_zeta1": "IPK-MBPO (ζ_bas = 1)",
    "ipk_mbpo_rollouts": "IPK-MBPO (MBPO's rollouts)",
    "ipk_mbpo_rollouts.actor": "IPK-MBPO (MBPO's rollouts) actor alone",
    "ipk_actor_rollouts": "IPK-MBPO (the actor's rollouts)",
    "ipk_actor_rollouts.actor": "IPK-MBPO (the actor's rollouts) actor alone",
}
# Colours by algorithm family (IPK-MBPO red, SAC blue, MBPO green, basic grey, prior brown); a
# "matched" baseline is a lighter shade of its family, a _te4 variant the same colour dashed, the
# actor alone its fused variant's colour dotted.
COLOURS = {
    "ipk": "#d62728",
    "ipk_stored": "#ff7f0e",
    "ipk_zeta1": "#e377c2",
    "ipk_mbpo_rollouts": "#8c564b",
    "ipk_actor_rollouts": "#bcbd22",
    "sac": "#1f4e99",
    "sac_matched": "#5aa5e0",
    "mbpo": "#1b7a1b",
    "mbpo_matched": "#7cc46a",
    "basic": "#555555",
    "prior": "#8c564b",
    "pilco": "#9467bd",
}
SPARE = ("#17becf", "#7f7f7f", "#aec7e8")
MAIN = ("ipk", "sac", "sac_matched", "mbpo", "mbpo_matched", "pilco", "basic", "prior")
TE4 = ("ipk_te4", "sac_te4", "sac_matched_te4", "mbpo_te4", "mbpo_matched_te4", "pilco", "basic", "prior")
BASELINES = ("basic", "prior", "sac", "sac_matched", "mbpo", "mbpo_matched", "pilco")
LEARNERS = ("sac", "sac_matched", "mbpo", "mbpo_matched", "pilco")  # the alternatives that learn
NON_LEARNERS = ("basic", "prior")
NO_TE4 = ("basic", "prior", "pilco")  # no target entropy: compared with IPK-MBPO at both
ABLATIONS = ("ipk_zeta1", "ipk_stored", "ipk_mbpo_rollouts", "ipk_actor_rollouts")
# (a, b) pairs beside "ipk - ablation": the prior's part at MBPO's rollout settings
PRIOR_AT_MBPO_SETTINGS = (("ipk_mbpo_rollouts", "mbpo"),)
IPK = (("ipk", ""), ("ipk_te4", "_te4"))  # IPK-MBPO at H̄=−2 and −4, the suffix of its baselines
# What experiments/paper.py runs (its VARIANTS and the derived prior); pilco comes from
# experiments/pilco_runs.py and is missing only where its setup-pilco.json says it ran.
# Variants beside the comparison: experiments/paper.py runs them only when --variants names them,
# so a record without them is complete.
BESIDE = ("ipk_actor_rollouts",)
EXPECTED = tuple(k for k in ORDER if "." not in k and k != "pilco" and k not in BESIDE)
LAST = 5  # the last window: the last 5 common epochs
PREFIX = {"": "eval_", "actor": "eval_actor_", "prior": "eval_prior_"}
RETURN_AXIS = "evaluation return (higher is better)"
TRAINING = ("kl", "zeta_bas", "mbpo_share")  # training-time columns, logged as they are named
# the model's diagnostics (docs/method.md §6.3), logged at each epoch's last model training
MODEL_COLUMNS = (
    "model_error_h1",
    "model_error_h5",
    "model_error_h20",
    "rollout_spread_h1",
    "rollout_spread_h5",
    "rollout_spread_h20",
    "rollout_terminated",
)


def order_key(key: str) -> tuple[int, str]:
    return (ORDER.index(key), "") if key in ORDER else (len(ORDER), key)


def split(key: str) -> tuple[str, str]:
    """ "ipk.actor" -> ("ipk", "eval_actor_"); "sac" -> ("sac", "eval_")."""
    variant, _, part = key.partition(".")
    return variant, PREFIX[part]


def label(key: str) -> str:
    if key in LABELS:
        return LABELS[key]
    variant, _, part = key.partition(".")
    base = LABELS.get(variant, variant)
    return {"": base, "actor": f"{base} actor alone", "prior": f"prior inside the {base} run"}[part]


def family(key: str) -> str:
    variant = key.partition(".")[0]
    return variant[: -len("_te4")] if variant.endswith("_te4") else variant


def colour(key: str) -> str:
    fam = family(key)
    if fam in COLOURS:
        return COLOURS[fam]
    for prefix in ("ipk", "sac_matched", "mbpo_matched", "sac", "mbpo"):
        if fam.startswith(prefix):
            return COLOURS[prefix]
    return SPARE[zlib.crc32(fam.encode()) % len(SPARE)]


def linestyle(key: str) -> str:
    variant, _, part = key.partition(".")
    if part:
        return ":"
    if variant in NON_LEARNERS or variant.endswith("_te4"):
        return "--"
    return "-"
