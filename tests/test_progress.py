"""Progress: a click bar on a terminal, periodic lines in a log, nothing when asked."""

from __future__ import annotations

import io

from nightloc.runtime.core.progress import LineProgress, progress_bar


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_lines_in_a_log_at_start_every_tenth_and_at_the_end():
    out = io.StringIO()
    with progress_bar(100, "describing", file=out) as bar:
        assert isinstance(bar, LineProgress)
        for _ in range(100):
            bar.update(1)
    lines = out.getvalue().splitlines()
    assert lines[0] == "describing: 0/100 ..."
    assert [ln.split(" (")[0] for ln in lines[1:-1]] == [f"describing: {k}/100" for k in range(10, 100, 10)]
    assert lines[-1].startswith("describing: 100/100 (100 %) done in")


def test_a_stopped_run_says_where_it_stopped():
    out = io.StringIO()
    try:
        with progress_bar(40, "localizing", file=out) as bar:
            bar.update(7)
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    assert out.getvalue().splitlines()[-1].startswith("localizing: 7/40 (18 %) stopped after")


def test_terminal_gets_a_bar_and_quiet_gets_nothing():
    tty = _Tty()
    with progress_bar(5, "rendering", file=tty) as bar:
        bar.update(5)
    assert "rendering" in tty.getvalue() and "5/5" not in tty.getvalue()  # click's bar, not lines
    quiet = io.StringIO()
    with progress_bar(5, "rendering", show=False, file=quiet) as bar:
        bar.update(5)
    assert quiet.getvalue() == ""
