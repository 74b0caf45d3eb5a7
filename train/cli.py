"""nightloc-train (issue #3)."""

from nightloc.runtime.cli_common import not_landed

main = not_landed("nightloc-train", 3)
