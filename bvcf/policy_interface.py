"""The one policy interface every method implements, and the registry of methods by name.

Shaped after LeRobot's ``PreTrainedPolicy`` (``src/lerobot/policies/pretrained.py``), smaller: a policy
is a ``torch.nn.Module`` built from its config dataclass, which declares what it needs and how it learns,
so that training, evaluation, the benchmarks and the web app treat every method alike and never probe
one for attributes. A method registers itself with :func:`register_policy`; :mod:`bvcf.registry`
imports every method's module, so importing the registry registers them all.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal, Optional

import torch
from tensordict import TensorDict
from torch import nn

Learning = Literal["offline", "online", "none"]


class Policy(nn.Module):
    """Base of every method.

    Class attributes a method declares:
        name: its registry name (the first it was registered under).
        config_class: its config dataclass.
        required_keys: the observation keys ``act`` and ``loss`` read.
        learns: ``offline`` (from demonstrations, through :meth:`loss`), ``online`` (in the simulator, with
            its own trainer) or ``none`` (nothing to train).
        window: consecutive steps per training sample, None for the trainer's ``--window``.
        supervised_steps: steps of each training window its loss supervises, None for all of them; an epoch
            passes every demonstration step once as a supervised one, so that the methods' epochs are alike.
        training_defaults: its own training recipe where the command line gives none (``lr``, ``batch_size``
            in windows per step); the trainer's defaults otherwise.
        padding: steps each demonstration episode is padded with, before and after
            (:func:`bvcf.data.dataset.pad_episodes`).
        replan_every: control steps one inference serves (an action chunk's horizon; 1 for a policy that
            infers at every step), for the benchmarks' per-step cost.
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type] = object
    required_keys: tuple[str, ...] = ()
    learns: ClassVar[Learning] = "offline"
    window: Optional[int] = None
    supervised_steps: Optional[int] = None
    training_defaults: ClassVar[dict] = {}
    padding: tuple[int, int] = (0, 0)
    replan_every: int = 1

    def reset(self, env_ids: Optional[torch.Tensor] = None) -> None:
        """Forget the memory of the given envs (all if None)."""
        raise NotImplementedError

    def act(self, obs: TensorDict) -> TensorDict:
        """One step for a (B,) batch of observations -> ``action`` (B, 7) and the diagnostics the method has."""
        raise NotImplementedError

    def executed(self, action: torch.Tensor) -> None:
        """The (B, 7) action the envs received for the last ``act``, where a wrapper changed it (the task
        scaffold's hold); a method that reads its commands in flight keeps this one. Default: nothing."""

    def compile_inference(self) -> bool:
        """Compile what ``act`` runs at every step (``torch.compile``; on the CPU it needs a C++ compiler) where
        the method supports it; True if it did. The first steps then take the compilation's seconds, and a
        new batch size compiles again. Default: nothing (False)."""
        return False

    def loss(self, batch: TensorDict) -> TensorDict:
        """Named loss terms (``loss`` the total) of a (B, T) window batch; methods that learn offline."""
        raise NotImplementedError(f"{type(self).__name__} does not learn from demonstrations")

    def fit_to_data(self, steps: TensorDict) -> None:
        """Statistics of the demonstrations the method keeps (normalisation, action ranges); default none."""

    masks_action_labels: ClassVar[bool] = False
    """the method's loss honours a batch's ``action_labelled`` (B, T) entry, where present: the steps it marks
    False teach the task scaffold's labels but not their command (``bvcf.train --dagger-labels targets``)"""

    reads_extrinsics: ClassVar[bool] = False
    """the method back-projects the picture through the reported camera extrinsics (``extrinsic``), so that a
    calibration error the picture does not show reaches what it does (``bvcf.train --dagger-augment-calibration``)"""

    averages_own_weights: bool = False
    """the method keeps an average of its weights itself (Diffusion Policy's EMA), so the training loop's
    ``--weight-average`` leaves it alone"""

    def optimizer(self, lr: float) -> torch.optim.Optimizer:
        """The optimizer that trains it at learning rate ``lr``. Default: Adam over the trainable parameters,
        fused (one kernel over all of them on the CPU and CUDA, the same update as the per-tensor loop)."""
        return torch.optim.Adam([p for p in self.parameters() if p.requires_grad], lr=lr, fused=True)

    def after_optimizer_step(self, step: int) -> None:
        """Called after every optimizer step, ``step`` of the run (0 the first): a method's own EMA of its
        weights; default nothing."""


METHODS: dict[str, tuple[type, type]] = {}
"""name -> (config class, policy class), filled by :func:`register_policy`"""


def register_policy(name: str, config_class: type):
    """Class decorator: register a :class:`Policy` under ``name`` with ``config_class``. A class may be
    registered under several names with different configs (BVCF and the static attention baseline)."""

    def register(cls: type) -> type:
        if not (isinstance(cls, type) and issubclass(cls, Policy)):
            raise TypeError(f"{cls!r} is not a bvcf.policy_interface.Policy")
        if name in METHODS:
            raise ValueError(f"a method named {name!r} is registered already ({METHODS[name][1].__name__})")
        METHODS[name] = (config_class, cls)
        if not cls.__dict__.get("name"):
            cls.name = name
            cls.config_class = config_class
        return cls

    return register


def build(name: str, config: Any) -> Policy:
    return METHODS[name][1](config)
