"""Progress of long work: a tqdm bar on a terminal; without one, a line every N items or every interval seconds."""

import io
import math

import mvstta._progress as progress
from mvstta._progress import Progress


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_without_a_terminal_a_line_every_n_items_or_every_interval_and_at_both_ends(monkeypatch, capsys):
    clock = iter([0.0, *range(1, 9), 20.0, 21.0, 22.0, 23.0])  # the start, then one reading per item
    monkeypatch.setattr(progress.time, "perf_counter", lambda: float(next(clock)))
    bar = Progress(12, "eval", every=5, interval=10.0)
    for done in range(1, 13):
        bar.update(done, rel=2.5)
    lines = capsys.readouterr().err.splitlines()
    # the first item; 5 items after it; item 9, 14 s after the last line; the last item
    assert [int(line.split()[1].split("/")[0]) for line in lines] == [1, 6, 9, 12]
    assert lines[0] == "eval: 1/12 (8%)  rel=2.5  left=~11s  1s elapsed"  # one item a second so far
    assert lines[-1] == "eval: 12/12 (100%)  rel=2.5  left=~0s  23s elapsed"


def test_an_estimate_given_replaces_the_rate_and_nan_says_it_is_not_known(capsys):
    bar = Progress(3, "synth", every=1)
    bar.update(1, left=math.nan)
    bar.update(2, left=12.4)
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].startswith("synth: 1/3 (33%)  left=?  ") and lines[1].startswith("synth: 2/3 (67%)  left=~12s  ")


def test_on_a_terminal_a_tqdm_bar(monkeypatch):
    term = _Terminal()
    monkeypatch.setattr(progress.sys, "stderr", term)
    bar = Progress(4, "train tiny", every=100)
    for done in range(1, 5):
        bar.update(done, loss=1.5)
    text = term.getvalue()
    assert "train tiny" in text and "4/4" in text and "loss=1.5" in text and "it/s" in text
    assert bar._bar.n == 4  # and closed at the last item


def test_disabled_writes_nothing(capsys):
    bar = Progress(3, "eval", enabled=False)
    for done in range(1, 4):
        bar.update(done)
    assert capsys.readouterr().err == ""
