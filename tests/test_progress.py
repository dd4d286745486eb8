"""Progress output: tqdm's bar on a terminal; plain, throttled lines when the stream is not one."""
import io

from lpwm.progress import PlainLines, progress_bar


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_plain_lines_throttle_and_keep_the_last_state():
    out, clock = io.StringIO(), FakeClock()
    f = PlainLines(out, interval=5.0, clock=clock)
    f.write("\rtrain: 0% 0/10")          # the first frame is shown at once
    for i in range(1, 10):
        clock.t = i                        # one frame a second
        f.write(f"\rtrain: {i * 10}% {i}/10   ")
    f.write("note\n")                     # a message passes through
    clock.t = 9.5
    f.write("\rtrain: 100% 10/10")
    f.write("\n")                          # tqdm's newline on close flushes the pending frame
    assert out.getvalue().splitlines() == ["train: 0% 0/10", "train: 50% 5/10", "note",
                                           "train: 100% 10/10"]


def test_progress_bar_off_a_terminal_prints_few_plain_lines():
    out = io.StringIO()
    bar = progress_bar(total=1000, desc="train", unit="step", file=out, interval=3600.0)
    for _ in range(1000):
        bar.update(1)
    bar.set_postfix(loss="1.25", refresh=True)
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith("train: 0% 0/1000")
    assert lines[1].startswith("train: 100% 1000/1000") and "loss=1.25" in lines[1]


def test_progress_bar_iterates_and_counts_without_total():
    out = io.StringIO()
    items = list(progress_bar(iter(range(7)), desc="gen", unit="ep", file=out, interval=0.0))
    assert items == list(range(7))
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("gen: 7 [") and "\r" not in out.getvalue()


def test_progress_bar_on_a_terminal_is_tqdm_bar():
    out = Terminal()
    with progress_bar(range(3), desc="x", file=out) as bar:
        for _ in bar:
            pass
    assert "\r" in out.getvalue() and "|" in out.getvalue()  # the usual redrawn bar
    out2 = io.StringIO()
    progress_bar(range(3), file=out2, disable=True).close()
    assert out2.getvalue() == ""
