"""The paper's baselines (section 4, Table 1), each behind the one policy interface of :mod:`bvcf.registry`."""
