"""The paper's analysis, one module per equation or algorithm: recursive reachability (Eqn 13, ``reach``), the
non-recursive baseline (``baseline``), the safety check (Eqn 14, ``safety``), the risk bound (``risk``), the plan
certificate, the compiled kernels, and the coverage statistics. Imports the contract only.
"""
