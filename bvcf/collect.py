"""``python -m bvcf.collect``: expert demonstrations; see :mod:`bvcf.data.demonstrations`."""

from bvcf.cli import run_command
from bvcf.data.demonstrations import CollectConfig, main

if __name__ == "__main__":
    run_command(main, CollectConfig)
