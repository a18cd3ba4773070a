"""``python -m bvcf.collect``: expert demonstrations; see :mod:`bvcf.data.collect`."""

from bvcf.cli import run_command
from bvcf.data.collect import CollectConfig, main

if __name__ == "__main__":
    run_command(main, CollectConfig)
