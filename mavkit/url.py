"""Connection URLs in pymavlink and MAVSDK spellings, parsed into one value.

Accepted forms
--------------
``udpin:HOST:PORT``, ``udpin://HOST:PORT``
    Bind ``HOST:PORT`` and listen; reply to whoever spoke last.
``udpout:HOST:PORT``, ``udpout://HOST:PORT``, ``udp://HOST:PORT`` (with a non-wildcard host)
    Send first to ``HOST:PORT`` from an ephemeral port.
``udp://:PORT`` or ``udp://0.0.0.0:PORT``
    MAVSDK's listening spelling: same as ``udpin``.
``serial:DEVICE[:BAUD]``, ``serial://DEVICE[:BAUD]``
    A serial port (default 921600 baud).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["ConnectionUrl", "UrlError", "parse_url"]

DEFAULT_BAUD = 921600


class UrlError(ValueError):
    """A connection URL could not be understood."""


@dataclass(frozen=True)
class ConnectionUrl:
    """A parsed connection URL.

    Attributes
    ----------
    kind : {"udpin", "udpout", "serial"}
    host : str
        Bind address (udpin) or destination (udpout); empty for serial.
    port : int
        UDP port; 0 for serial.
    device : str
        Serial device path; empty for UDP.
    baud : int
        Serial baud rate; 0 for UDP.
    """

    kind: Literal["udpin", "udpout", "serial"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def _host_port(text: str, original: str) -> tuple[str, int]:
    host, sep, port_text = text.rpartition(":")
    if not sep:
        raise UrlError(f"{original!r}: expected HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise UrlError(f"{original!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536:
        raise UrlError(f"{original!r}: port {port} is out of range 1..65535")
    return host, port


def parse_url(url: str) -> ConnectionUrl:
    """Parse a connection URL (see the module docstring for the forms).

    Raises
    ------
    UrlError
        With a message naming the URL and what is wrong.
    """
    if not isinstance(url, str) or not url.strip():
        raise UrlError("empty connection URL")
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise UrlError(f"{url!r}: expected a scheme such as udpin:, udpout:, udp:// or serial:")
    rest = rest[2:] if rest.startswith("//") else rest
    scheme = scheme.lower()
    if scheme in ("udpin", "udpout", "udp"):
        host, port = _host_port(rest, url)
        if scheme == "udp":
            scheme = "udpin" if host in ("", "0.0.0.0", "::") else "udpout"
        if scheme == "udpin":
            host = host or "0.0.0.0"
        elif not host:
            raise UrlError(f"{url!r}: udpout needs a destination host")
        return ConnectionUrl(kind=scheme, host=host, port=port)  # type: ignore[arg-type]
    if scheme == "serial":
        device, baud = rest, DEFAULT_BAUD
        head, sep2, tail = rest.rpartition(":")
        if sep2 and tail.isdigit():
            device, baud = head, int(tail)
        if not device:
            raise UrlError(f"{url!r}: serial needs a device path")
        return ConnectionUrl(kind="serial", device=device, baud=baud)
    raise UrlError(f"{url!r}: unknown scheme {scheme!r}; use udpin:, udpout:, udp:// or serial:")
