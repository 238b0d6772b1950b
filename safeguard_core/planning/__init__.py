"""Planning: Algorithm 1 (``safeguard``), its candidate samplers, the run-time filter, and ``verify``, which
re-checks a plan certificate from its file. Imports the contract and the analysis.
"""
