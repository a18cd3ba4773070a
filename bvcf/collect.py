"""``python -m bvcf.collect``: expert demonstrations; see :mod:`bvcf.data.collect`."""

import tyro

from bvcf.data.collect import CollectConfig, main

if __name__ == "__main__":
    main(tyro.cli(CollectConfig))
