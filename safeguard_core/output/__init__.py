"""Output: figures (``plotting``) and files that are complete or not there (``atomic``). Imports the contract and
the analysis.
"""
