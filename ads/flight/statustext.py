"""STATUSTEXT repeat limiting: the same text at most once per interval, repeats counted.

A STATUSTEXT goes to every ground station on the link and is shown to the operator, so a text
that repeats (a GCS that sends an unsupported command every 2 s, a sensor that flaps between
silent and back) must not flood the link or the operator's log. Limiting is per text, so a
distinct event is never held back by another: the first occurrence of a text goes out at once;
repeats within ``interval_s`` (wall time) are counted, not sent; when the interval ends with
repeats counted, one summary goes out (``"<text> (+N in 10 s)"``, cut to the standard's 50
characters) and a new interval starts, so a text that keeps repeating is sent once per interval
with its count and nothing is lost. Texts that carry their own time (``mode sun -> eclipse at
t=120.5 s``) are distinct and never limited.

Pure: the caller passes wall time. Memory holds the texts seen within the last interval only.
"""

from __future__ import annotations

STATUSTEXT_CHARS = 50     # MAVLink STATUSTEXT.text: char[50]


class RepeatLimiter:
    """Per-text repeat limiting of status texts.

    Parameters
    ----------
    interval_s : float
        Wall time (s) within which a text is sent at most once; 0 sends every text.
    """

    def __init__(self, interval_s: float) -> None:
        self.interval_s = float(interval_s)
        self._open: dict[str, list] = {}     # text -> [interval end (s), repeats held]
        self._next_end = float("inf")
        self.suppressed = 0                  # repeats held back since start (each summarised)

    def admit(self, text: str, now_s: float) -> list[str]:
        """The texts to send now for one occurrence of ``text`` at wall time ``now_s``: the
        text itself, or nothing while it is held back (plus any summary now due)."""
        if self.interval_s <= 0:
            return [text]
        out = self.due(now_s)
        entry = self._open.get(text)
        if entry is None:
            end = now_s + self.interval_s
            self._open[text] = [end, 0]
            self._next_end = min(self._next_end, end)
            out.append(text)
        else:
            entry[1] += 1
            self.suppressed += 1
        return out

    def due(self, now_s: float) -> list[str]:
        """Summaries of the texts whose interval has ended with repeats held (call it now and
        then, e.g. with the heartbeat); forgets the texts that did not repeat."""
        if now_s < self._next_end:
            return []
        out = []
        nxt = float("inf")
        for text in list(self._open):
            entry = self._open[text]
            if entry[0] <= now_s:
                if entry[1] == 0:
                    del self._open[text]
                    continue
                out.append(self.summary(text, entry[1]))
                entry[0] = now_s + self.interval_s
                entry[1] = 0
            nxt = min(nxt, entry[0])
        self._next_end = nxt
        return out

    def flush(self) -> list[str]:
        """Summaries of every text with repeats held, at once (at the end of a run)."""
        out = [self.summary(t, e[1]) for t, e in self._open.items() if e[1]]
        self._open.clear()
        self._next_end = float("inf")
        return out

    def summary(self, text: str, repeats: int) -> str:
        suffix = f" (+{repeats} in {self.interval_s:g} s)"
        return text[:STATUSTEXT_CHARS - len(suffix)] + suffix
