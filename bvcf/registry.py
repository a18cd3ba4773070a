"""Method name -> policy constructor: train, evaluate, bench and web build every policy from here.

A constructor takes the method's config (a dataclass) and returns a module
with ``reset(env_ids)``, ``act(obs) -> TensorDict`` and, if trainable,
``loss(batch) -> TensorDict``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from bvcf.baselines.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from bvcf.baselines.dvs import DVSConfig, DVSPolicy
from bvcf.baselines.ibvs import IBVSConfig, IBVSPolicy
from bvcf.baselines.rl_ppo import RLPPOConfig, RLPPOPolicy
from bvcf.baselines.vla_fusion import VLAFusionConfig, VLAFusionPolicy
from bvcf.model.policy import BVCFConfig, BVCFPolicy, StaticAttentionConfig

METHODS: dict[str, tuple[type, Callable[[Any], Any]]] = {
    "bvcf": (BVCFConfig, BVCFPolicy),
    "static_attention": (StaticAttentionConfig, BVCFPolicy),
    "dvs": (DVSConfig, DVSPolicy),
    "diffusion_policy": (DiffusionPolicyConfig, DiffusionPolicy),
    "vla_fusion": (VLAFusionConfig, VLAFusionPolicy),
    "ibvs": (IBVSConfig, IBVSPolicy),
    "rl_ppo": (RLPPOConfig, RLPPOPolicy),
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


def is_trainable(method: str) -> bool:
    """Whether the method learns (from demonstrations through a ``loss``, or online); IBVS, for one, does not."""
    method_config(method)  # the error for an unknown name
    return hasattr(METHODS[method][1], "loss") or learns_online(method)


def learns_online(method: str) -> bool:
    """Whether the method trains in the simulator (RL) rather than on demonstrations."""
    return bool(getattr(METHODS[method][1], "learns_online", False))


def build_policy(method: str, config: Any):
    return METHODS[method][1](config)


def load_policy(checkpoint_path, device: str = "cpu"):
    """(policy in eval mode, the checkpoint's identity: method, task, camera_size, policy config) from a
    checkpoint written by :mod:`bvcf.train`."""
    from pathlib import Path

    import torch

    path = Path(checkpoint_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint (python -m bvcf.train --run-dir {path.parent} writes one)")
    checkpoint = torch.load(path, map_location=device, weights_only=False)
    identity = checkpoint.get("identity") if isinstance(checkpoint, dict) else None
    if not identity or "method" not in identity:
        raise ValueError(f"{path} is not a bvcf.train checkpoint (no identity)")
    policy = build_policy(identity["method"], method_config(identity["method"], **identity.get("policy", {})))
    policy.load_state_dict(checkpoint["model"])
    return policy.to(device).eval(), identity


def method_label(method: str, policy_fields: dict) -> str:
    """The name a trained policy goes by in evaluation: the method, plus the ablation switches its config
    has on (``bvcf-no_uaaf``)."""
    config = method_config(method, **policy_fields)
    switched = [name for name, changes in ABLATIONS.items()
                if method == "bvcf" and all(getattr(config, k, None) == v for k, v in changes.items())]
    return "-".join([method, *switched])
