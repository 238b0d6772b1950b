"""``python -m safeguard_core`` = the ``safeguard`` command."""

from .cli import entry

entry()
