"""Method name -> policy: train, evaluate, bench and web build every policy from here.

Every method is a :class:`bvcf.policy_interface.Policy` registered under its name with its config dataclass
(:func:`bvcf.policy_interface.register_policy`); importing this module loads them all. Here too: the ablations
and the label of a trained policy.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any

# the methods register themselves as their modules load: this order is the order they are listed in
from bvcf.model.policy import BVCFConfig, BVCFPolicy, StaticAttentionConfig  # noqa: F401
from bvcf.baselines.dvs import DVSConfig, DVSPolicy  # noqa: F401
from bvcf.baselines.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig  # noqa: F401
from bvcf.baselines.vla_fusion import VLAFusionConfig, VLAFusionPolicy  # noqa: F401
from bvcf.baselines.ibvs import IBVSConfig, IBVSPolicy  # noqa: F401
from bvcf.baselines.rl_ppo import RLPPOConfig, RLPPOPolicy  # noqa: F401
from bvcf.policy_interface import METHODS, Policy, build

ABLATIONS = {"no_uaaf": dict(fusion="equal"),
             "no_gat_tf": dict(graph_attention=False, temporal_memory=False),
             "no_graph_attention": dict(graph_attention=False),
             "no_temporal_memory": dict(temporal_memory=False),
             "no_e2e": dict(e2e=False)}
"""ablation switch -> the BVCF config fields it sets: the paper's w/o UAAF, w/o GAT-TF (graph attention and
temporal memory both), each half of GAT-TF alone, and w/o end-to-end optimisation"""
NO_SCAFFOLD = "no_scaffold"
"""the label switch of a run trained and evaluated without the task scaffold (bvcf.scaffold): what it adds"""

TABLE1_METHODS = ("bvcf", "ibvs", "dvs", "rl_ppo", "static_attention", "diffusion_policy", "vla_fusion",
                  f"bvcf-{NO_SCAFFOLD}")
"""the paper's Table 1: BVCF and its six baselines, then BVCF without the task scaffold"""
TABLE2_METHODS = ("bvcf", *(f"bvcf-{switch}" for switch in ABLATIONS), "static_attention")
"""the paper's Table 2: BVCF, its ablations and static attention fusion"""
SWITCHES = (*ABLATIONS, NO_SCAFFOLD)
"""every switch a label may carry after ``bvcf``, in the order a label lists them"""
EXPERT_LABEL = "expert"
"""the privileged scripted expert, evaluated as a reference row: it reads the true state, so it is what is
achievable on the task and level, not a competitor (no p-value against it)"""
TABLE1_ROWS = (*TABLE1_METHODS, EXPERT_LABEL)
"""Table 1's rows: the paper's seven methods, then the privileged expert as a reference row"""


def method_config(method: str, **fields) -> Any:
    """The method's config with the given fields (unknown ones are ignored: they belong to other methods)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    config_class, _ = METHODS[method]
    names = {f.name for f in dataclasses.fields(config_class)}
    if "fusion" in names and "fusion" not in fields and ({"uaaf", "static_fusion"} & set(fields)):
        # a checkpoint written before the two switches became one choice
        fields = dict(fields, fusion="learned" if fields.get("static_fusion") else
                      ("uncertainty" if fields.get("uaaf", True) else "equal"))
    if "gat_tf" in fields and "graph_attention" in names and "graph_attention" not in fields:
        # a label of a checkpoint written before GAT-TF's two halves became two switches
        fields = dict(fields, graph_attention=fields["gat_tf"], temporal_memory=fields["gat_tf"])
    return config_class(**{k: v for k, v in fields.items() if k in names})


def is_trainable(method: str) -> bool:
    """Whether the method learns (from demonstrations through a ``loss``, or online); IBVS, for one, does not."""
    method_config(method)  # the error for an unknown name
    return METHODS[method][1].learns != "none"


def learns_online(method: str) -> bool:
    """Whether the method trains in the simulator (RL) rather than on demonstrations."""
    return METHODS[method][1].learns == "online"


def build_policy(method: str, config: Any) -> Policy:
    return build(method, config)


def method_label(method: str, policy_fields: dict, scaffold: bool = True) -> str:
    """The name a trained policy goes by in evaluation: the method, plus the ablation switches its config
    has on (``bvcf-no_uaaf``; a switch whose fields an earlier one already set is not repeated), plus
    ``no_scaffold`` for a BVCF run without the task scaffold."""
    config = method_config(method, **policy_fields)
    switched, covered = [], set()
    for name, changes in ABLATIONS.items():
        if method == "bvcf" and not set(changes) <= covered \
                and all(getattr(config, k, None) == v for k, v in changes.items()):
            switched.append(name)
            covered |= set(changes)
    if method == "bvcf" and not scaffold:
        switched.append(NO_SCAFFOLD)
    return "-".join([method, *switched])


def ablation_flag(switch: str) -> str:
    """The ``bvcf.train`` flag of an ablation switch (``no_uaaf`` -> ``--no-uaaf``)."""
    return "--" + switch.replace("_", "-")


def parse_label(label: str) -> tuple[str, tuple[str, ...]]:
    """(method, ablation switches) of an evaluation label such as ``bvcf-no_uaaf``; the whole label is
    checked, so a misspelled switch or anything else after the method is a ValueError naming it."""
    method, *switches = str(label).split("-")
    if method not in METHODS:
        close = difflib.get_close_matches(method, METHODS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown method {label!r}{hint}; valid: {', '.join(METHODS)}, and "
                         f"{', '.join('bvcf-' + s for s in SWITCHES)} for the ablations")
    for switch in switches:
        if method != "bvcf" or switch not in SWITCHES:
            close = difflib.get_close_matches(switch, SWITCHES, n=1) if method == "bvcf" else []
            hint = f" (did you mean bvcf-{close[0]}?)" if close else ""
            raise ValueError(f"{label!r}: {switch!r} is not an ablation of {method}{hint}; valid labels: "
                             f"{', '.join(METHODS)}, {', '.join('bvcf-' + s for s in SWITCHES)}")
    if len(set(switches)) != len(switches) or list(switches) != [s for s in SWITCHES if s in switches]:
        canonical = "-".join([method, *[s for s in SWITCHES if s in switches]])
        raise ValueError(f"{label!r}: write it as {canonical!r}")
    return method, tuple(switches)
