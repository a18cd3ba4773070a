"""The BVCF model of the paper's section 3, one module per part.

perception (eq. 5-7) -> control (eq. 3-4, 8-12) -> UAAF (eq. 13-14)
-> GAT-TF (eq. 15-17) -> action head; loss (eq. 18-23).
"""
