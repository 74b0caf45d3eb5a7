"""nightloc-synth (issue #2)."""

from .cli_common import not_landed

cli = not_landed("nightloc-synth", 2)
