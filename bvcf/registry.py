"""Method name -> policy constructor: train, evaluate, bench and web build every policy from here.

A constructor takes the method's config (a dataclass) and returns a module
with ``reset(env_ids)``, ``act(obs) -> TensorDict`` and, if trainable,
``loss(batch) -> TensorDict``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from bvcf.model.policy import BVCFConfig, BVCFPolicy

METHODS: dict[str, tuple[type, Callable[[Any], Any]]] = {
    "bvcf": (BVCFConfig, BVCFPolicy),
}
"""name -> (config class, constructor)"""

ABLATIONS = {"no_uaaf": dict(uaaf=False), "no_gat_tf": dict(gat_tf=False), "no_e2e": dict(e2e=False)}
"""ablation switch -> the BVCF config fields it sets"""


def method_config(method: str, **fields) -> Any:
    """The method's config with the given fields (unknown ones are ignored: they belong to other methods)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    config_class, _ = METHODS[method]
    names = {f.name for f in dataclasses.fields(config_class)}
    return config_class(**{k: v for k, v in fields.items() if k in names})


def build_policy(method: str, config: Any):
    return METHODS[method][1](config)
