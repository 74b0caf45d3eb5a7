"""nightloc-run (issue #5)."""

from .cli_common import not_landed

cli = not_landed("nightloc-run", 5)
