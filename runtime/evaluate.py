"""nightloc-evaluate (issue #5)."""

from .cli_common import not_landed

cli = not_landed("nightloc-evaluate", 5)
