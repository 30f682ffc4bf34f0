"""Where the recorder streams the recording while the run goes on, beside its `.rrd` file, over rerun's own gRPC.

Two ways, as the `--view` flag of `fasm recorder` and `fasm up` spells them:

    --view PORT    serve a Rerun Relay on 127.0.0.1:PORT, which a viewer joins with
                   `rerun --connect rerun+http://127.0.0.1:PORT/relay` (the relay keeps what was sent, up to rerun's
                   1 GiB default, so a viewer that connects late still gets the run from its start)
    --view URL     connect to the viewer (or relay) the user started, e.g. `rerun` listens on
                   rerun+http://127.0.0.1:9876/proxy

No rerun import here: the launcher reads the flag before any process starts.
"""

from __future__ import annotations

from dataclasses import dataclass

from fasm.errors import ConfigError

LOOPBACK = "127.0.0.1"  # a served relay accepts viewers from this machine only
SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


@dataclass(frozen=True)
class LiveView:
    """A relay the recorder serves on the loopback `port`, or the viewer at `url` it connects to (exactly one)."""

    port: int | None = None
    url: str | None = None

    def __post_init__(self) -> None:
        if (self.port is None) == (self.url is None):
            raise ConfigError(f"a live view is a port to serve or a URL to connect to, got port={self.port}, "
                              f"url={self.url!r}")
        if self.port is not None and not 1 <= self.port <= 65535:
            raise ConfigError(f"--view {self.port}: a port to serve the live view on is 1..65535")
        url = self.url
        if url is not None and not (url.startswith(SCHEMES) and url.rstrip("/").endswith(("/relay", "/proxy"))):
            raise ConfigError(f"--view {url}: a viewer's URL starts with {', '.join(SCHEMES)} and ends with /relay "
                              "or /proxy (e.g. rerun+http://127.0.0.1:9876/proxy, where `rerun` listens), or give a "
                              "port to serve the live view on")

    @classmethod
    def parse(cls, text: str) -> LiveView:
        """`--view`'s value: a port number serves a relay there, anything else is the URL of a viewer."""
        text = text.strip()
        if text.isdigit():
            return cls(port=int(text))
        return cls(url=text)

    @property
    def serves(self) -> bool:
        """Whether the recorder hosts the relay (viewers connect to it) rather than connecting to a viewer."""
        return self.port is not None

    @property
    def viewer_url(self) -> str:
        """The URL of the stream: the relay a viewer connects to, or the viewer the recorder connects to."""
        return f"rerun+http://{LOOPBACK}:{self.port}/relay" if self.url is None else self.url

    def flag(self) -> str:
        """The value of `--view` that gives this live view."""
        return str(self.port) if self.url is None else self.url

    def describe(self) -> str:
        """One line for the user: what to run to watch the run live."""
        if self.serves:
            return f"live view served: watch with `rerun --connect {self.viewer_url}`"
        return f"live view streamed to the viewer at {self.viewer_url}"
