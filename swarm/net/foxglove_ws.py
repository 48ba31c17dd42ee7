"""The live view: viewer messages served over Foxglove's WebSocket protocol
(docs/viewer.md).

The server is the ``foxglove-sdk`` package's (a Rust server in a thread pool of its
own; clients subscribe to the channels they show, and a channel nobody subscribes to
costs one check per message).  Each topic becomes a JSON channel with its JSON Schema,
advertised when its first message is sent, so that Foxglove and Lichtblick show what a
recorded viewer file shows.  The messages come already made, as bytes, from the same
code that writes the file (``swarm.log.viewer``); this module only carries them, and
knows nothing of what they mean.

The SDK speaks the subprotocol ``foxglove.sdk.v1``: Foxglove opens it, and so does
Lichtblick since its pull request #819 (December 2025); older Lichtblick releases offer
only ``foxglove.websocket.v1`` and fail to connect.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable

__all__ = ["LiveView", "LiveViewError", "DEFAULT_VIEW_PORT"]

DEFAULT_VIEW_PORT = 8765


class LiveViewError(RuntimeError):
    """The server could not start (port taken, unknown host); one line."""


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` (port 0: a free one).

    Args:
        host: address to listen on (loopback by default; 0.0.0.0 for other machines).
        port: TCP port.
        schema_of: topic -> (schema name, JSON Schema bytes) of its channel.
        name: the server's name, shown by the viewer.
        topics: channels to create before the server listens (a client then finds them
            advertised when it connects: no race between its subscription and their
            creation); others are created with their first message.
    """

    def __init__(self, host: str, port: int, schema_of: Callable[[str], tuple[str, bytes]],
                 name: str = "swarm", topics: Iterable[str] = ()) -> None:
        import foxglove
        from foxglove.websocket import Capability

        self._foxglove = foxglove
        self._schema_of = schema_of
        self._ctx = foxglove.Context()
        self._channels: dict[str, object] = {}
        self._lock = threading.Lock()
        self.host = host
        self.messages = 0
        for topic in topics:
            self._channel(topic)
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._ctx,
                                                 capabilities=[Capability.Time])
        except RuntimeError as exc:
            text = " ".join(str(exc).split()).removeprefix("FoxgloveError: ")
            raise LiveViewError(f"cannot serve the live view on {host}:{port}: {text}") \
                from None
        self.port = int(self._server.port)

    @property
    def url(self) -> str:
        """The address to open in Foxglove or Lichtblick (Open connection)."""
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str):
        ch = self._channels.get(topic)
        if ch is None:
            with self._lock:
                ch = self._channels.get(topic)
                if ch is None:
                    name, schema = self._schema_of(topic)
                    ch = self._channels[topic] = self._foxglove.Channel(
                        topic, schema=self._foxglove.Schema(name=name, encoding="jsonschema",
                                                            data=schema),
                        message_encoding="json", context=self._ctx)
        return ch

    def send(self, topic: str, data: bytes, log_ns: int) -> None:
        """Send one JSON message on ``topic`` (its channel advertised the first time)."""
        self._channel(topic).log(data, log_time=int(log_ns))
        self.messages += 1

    def write(self, out) -> None:
        """A ``swarm.log.viewer.Out`` (the viewer's sink interface); a scene also tells
        the clients the time."""
        self.send(out.topic, out.data, out.log_ns)
        if out.topic == "/scene":
            self._server.broadcast_time(int(out.log_ns))

    def close(self) -> None:
        try:
            self._server.stop()
        except Exception:  # already stopped
            pass
