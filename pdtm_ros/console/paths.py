"""What the console, the launcher and the pdtm command share (no aiohttp import)."""
import argparse

from pdtm_ros.interfaces import CONSOLE_URL_FILE as URL_FILE  # noqa: F401 (RUN/console.url, 0600)


def tcp_port(text: str) -> int:
    """argparse type of a TCP port option: 0 (any free one) to 65535."""
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is no TCP port: give 0 (any free one) to 65535")
    return port


def add_arguments(p) -> None:
    """`pdtm console`'s arguments."""
    p.add_argument("run", help="a running or finished `pdtm rig` output directory, a bag, or a `pdtm simulate` output")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                   help="address to serve on (default 127.0.0.1: this machine only; another exposes the console)")
    p.add_argument("--port", type=tcp_port, default=0, help="TCP port (default: any free one, printed)")
