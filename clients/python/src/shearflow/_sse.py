"""A server-sent events decoder (the WHATWG event-stream format) over byte chunks.

It is its own code rather than httpx-sse's `iter_sse`, because that hides comment lines: the
server's keep-alive comments (every 4 s while a run is idle) are what lets `Run.wait`
honour its timeout while nothing else arrives, so the decoder reports them too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator, List, Optional, Union


@dataclass(frozen=True)
class RawEvent:
    """A dispatched event: its `id` field (`None` when the event had none), `event` name
    (`"message"` when it had none) and `data` (the data lines joined by newlines)."""

    id: Optional[str]
    event: str
    data: str


class Comment:
    """A comment line (`:` ...), such as a keep-alive."""

    __slots__ = ("text",)

    def __init__(self, text: str) -> None:
        self.text = text


Item = Union[RawEvent, Comment]


class SseDecoder:
    """Feed it byte chunks as they arrive (`feed`), then `close()` at the end of the stream;
    each returns the events and comments completed by that input. A partial line or an event
    not yet closed by a blank line is never returned: on a broken connection it is dropped,
    and the reconnect (with Last-Event-ID) gets it whole."""

    def __init__(self) -> None:
        self._buffer = b""
        self._first = True
        self._id: Optional[str] = None
        self._event = ""
        self._data: List[str] = []
        self._has_fields = False

    def feed(self, chunk: bytes) -> List[Item]:
        self._buffer += chunk
        out: List[Item] = []
        while True:
            cr = self._buffer.find(b"\r")
            lf = self._buffer.find(b"\n")
            if cr < 0 and lf < 0:
                break
            if cr >= 0 and (lf < 0 or cr < lf):
                if cr == len(self._buffer) - 1:
                    break  # a CR at the end: wait for the next chunk to see whether LF follows
                end, skip = cr, 2 if self._buffer[cr + 1 : cr + 2] == b"\n" else 1
            else:
                end, skip = lf, 1
            line = self._buffer[:end]
            self._buffer = self._buffer[end + skip :]
            item = self._line(line)
            if item is not None:
                out.append(item)
        return out

    def close(self) -> List[Item]:
        """The end of the stream: a lone CR still buffered ends a line; an unterminated line
        and an event without its blank line are discarded (as the format says)."""
        out: List[Item] = []
        if self._buffer.endswith(b"\r"):
            item = self._line(self._buffer[:-1])
            if item is not None:
                out.append(item)
        self._buffer = b""
        self._reset()
        return out

    def _reset(self) -> None:
        self._id = None
        self._event = ""
        self._data = []
        self._has_fields = False

    def _line(self, raw: bytes) -> Optional[Item]:
        line = raw.decode("utf-8", errors="replace")
        if self._first:
            self._first = False
            if line.startswith("\ufeff"):
                line = line[1:]
        if line == "":
            if not self._has_fields:
                return None
            event = RawEvent(self._id, self._event or "message", "\n".join(self._data))
            self._reset()
            return event
        if line.startswith(":"):
            return Comment(line[1:])
        name, colon, value = line.partition(":")
        if colon and value.startswith(" "):
            value = value[1:]
        if name == "data":
            self._data.append(value)
        elif name == "event":
            self._event = value
        elif name == "id":
            if "\0" not in value:
                self._id = value
        else:
            return None  # `retry` and unknown fields are ignored
        self._has_fields = True
        return None


def decode_all(chunks: Iterable[bytes]) -> Iterator[Item]:
    """Every item of a whole stream given as chunks."""
    decoder = SseDecoder()
    for chunk in chunks:
        yield from decoder.feed(chunk)
    yield from decoder.close()
