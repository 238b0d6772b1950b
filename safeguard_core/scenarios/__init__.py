"""Scenarios: the TOML data model and its validation (``scenario``), files, registered names and ``--set``
overrides (``files``), and the packaged ``rover.toml``. Imports every layer below it.
"""
