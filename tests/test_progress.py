"""The progress bar: drawn on a terminal, silent elsewhere or when quiet."""

import io

from jaxcal._progress import progress, track


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_bar_counts_to_the_total_on_a_terminal():
    stream = Terminal()
    with progress(10, "start", unit="trials", stream=stream) as bar:
        bar.update(4, label="cell 1")
        bar.update(6, label="cell 2")
    text = stream.getvalue()
    last = text.rstrip("\n").split("\r")[-1]
    assert last.startswith("[") and "10/10 trials 100%" in last and "cell 2" in last
    assert "ETA" not in last  # nothing left to wait for
    assert text.endswith("\n") and text.count("\n") == 1


def test_resumed_bar_starts_from_initial():
    stream = Terminal()
    bar = progress(8, unit="trials", initial=6, stream=stream)
    bar.update(1)
    bar.update(1)
    bar.close()
    bar.close()  # closing twice ends the line once
    assert "8/8 trials" in stream.getvalue() and stream.getvalue().count("\n") == 1


def test_silent_when_quiet_or_not_a_terminal():
    for stream, quiet in ((Terminal(), True), (io.StringIO(), False)):
        with progress(3, "x", quiet=quiet, stream=stream) as bar:
            bar.update(3)
        assert stream.getvalue() == ""
        assert bar.done == 3  # still counts


def test_track_yields_every_item():
    assert list(track(range(5), "items", quiet=True)) == [0, 1, 2, 3, 4]
