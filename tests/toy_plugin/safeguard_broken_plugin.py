"""A third-party plugin that fails on import (the test checks the error names it)."""

raise RuntimeError("boom")
