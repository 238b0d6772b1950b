"""Closed-loop Monte Carlo (``simulate``) and the coverage validation of one scenario's sets against it
(``validate``). Imports the contract, the analysis and planning.
"""
