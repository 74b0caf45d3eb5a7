"""nightloc-export (issue #4)."""

from nightloc.runtime.cli_common import not_landed

main = not_landed("nightloc-export", 4)
