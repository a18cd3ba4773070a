"""``python -m bvcf.variant``: a trained checkpoint with closed-loop options of its policy changed, weights unchanged.

Some options of a policy's config hold no parameter and change only how the trained weights act (its config
class's ``closed_loop_fields``, such as BVCF's ``aligned_descent``): they can be tried on a trained policy without
training it again. The
variant is a new checkpoint, so that evaluation reports it under its own identity, which records where it came
from (``variant_of``: the source file and the fields changed). Only the config class's ``closed_loop_fields``
may be changed; anything else would act on weights trained for another model.

    python -m bvcf.variant runs/peg/checkpoint.pt runs/peg-level/checkpoint.pt --set level_camera=true
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import tyro

from bvcf.checkpoint import CheckpointError, atomic_save, load_checkpoint, saved_policy_fields
from bvcf.registry import METHODS, build_policy, method_config


@dataclass
class VariantConfig:
    """Args:
    source: the trained checkpoint.
    out: where the variant is written (refused where it would overwrite ``source``).
    set: FIELD=VALUE pairs of the policy config's closed-loop fields, VALUE as JSON (``true``, ``0.005``).
    """

    source: tyro.conf.Positional[Path]
    out: tyro.conf.Positional[Path]
    set: tuple[str, ...] = field(default_factory=tuple)


def parse_assignments(pairs: tuple[str, ...], allowed: tuple[str, ...]) -> dict:
    """{field: value} from FIELD=VALUE strings; ValueError naming the allowed fields for any other."""
    if not pairs:
        raise ValueError(f"--set names no field; closed-loop fields: {', '.join(allowed) or 'none'}")
    changes = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or name not in allowed:
            raise ValueError(f"--set {pair!r}: expected FIELD=VALUE with FIELD one of {', '.join(allowed) or 'none'}")
        try:
            changes[name] = json.loads(text)
        except json.JSONDecodeError:
            raise ValueError(f"--set {pair!r}: VALUE must be JSON (true, false, a number)") from None
    return changes


def write_variant(source: Path, out: Path, pairs: tuple[str, ...]) -> dict:
    """Write ``source`` with its policy's closed-loop fields set by the FIELD=VALUE ``pairs`` to ``out``; returns
    the new identity. The variant is built and its weights loaded before anything is written, so a bad value is
    refused."""
    if Path(out).resolve() == Path(source).resolve():
        raise ValueError(f"{out}: the variant would overwrite its source; give another path")
    checkpoint = load_checkpoint(source)
    identity = checkpoint["identity"]
    method = identity.get("method")
    if method not in METHODS:
        raise CheckpointError(f"{source}: unknown method {method!r}")
    changes = parse_assignments(pairs, tuple(getattr(METHODS[method][0], "closed_loop_fields", ())))
    fields = {**saved_policy_fields(identity), **changes}
    config = method_config(method, **fields)  # the config's own checks refuse a bad value
    build_policy(method, config).load_state_dict(checkpoint["model"])
    saved = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name in fields}
    earlier = identity.get("variant_of")
    identity = dict(identity, policy=saved, variant_of=dict(
        source=str(earlier["source"] if earlier else source), changed={**(earlier or {}).get("changed", {}), **changes}))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    atomic_save(dict(checkpoint, identity=identity), Path(out))
    return identity


def main(config: VariantConfig) -> dict:
    identity = write_variant(config.source, config.out, config.set)
    print(f"{config.out}: {identity['method']} on {identity['task']}, "
          + ", ".join(f"{k}={v}" for k, v in identity["variant_of"]["changed"].items()))
    return identity


if __name__ == "__main__":
    from bvcf.cli import run_command

    run_command(main, VariantConfig)
