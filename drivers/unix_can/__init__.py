"""A CAN bus between processes of one host over a Unix socket: the `unix_can` python-can interface
(`bus.UnixCanBus`), the socket that carries the bus (`hub.UnixCanHub`) and the byte framing of
frames on it (`framing`, a pure codec)."""

from .bus import INTERFACE_NAME, UnixCanBus, ensure_registered
from .framing import CanFramingError
from .hub import HubStats, UnixCanHub, UnixCanHubError, check_socket_path, socket_is_served

__all__ = [
    "INTERFACE_NAME",
    "CanFramingError",
    "HubStats",
    "UnixCanBus",
    "UnixCanHub",
    "UnixCanHubError",
    "check_socket_path",
    "ensure_registered",
    "socket_is_served",
]
