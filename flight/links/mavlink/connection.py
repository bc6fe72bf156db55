"""--link addresses of a MAVLink vehicle, and the MAVLink 2 signing key."""

from __future__ import annotations

import hashlib
from pathlib import Path

from flight.config import read_capped
from flight.links.protocol import LinkError


def parse_link_spec(spec: str) -> tuple[str, int | None]:
    """(pymavlink device string, baud or None) from a --link value: mavlink://HOST:PORT
    (UDP towards a vehicle listening on PORT, e.g. `bopomdp sitl`), udpin:HOST:PORT,
    udpout:HOST:PORT, tcp:HOST:PORT, or a serial DEVICE:BAUD such as /dev/ttyUSB0:57600.
    ValueError on anything else."""
    def host_port(rest: str) -> str:
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"bad MAVLink address {spec!r}: expected HOST:PORT")
        return f"{host}:{port}"

    if spec.startswith("mavlink://"):
        return "udpout:" + host_port(spec[len("mavlink://"):]), None
    for scheme in ("udpin:", "udpout:", "tcp:"):
        if spec.startswith(scheme):
            return scheme + host_port(spec[len(scheme):]), None
    if spec.startswith("/dev/") or spec.upper().startswith("COM"):
        dev, sep, baud = spec.rpartition(":")
        if sep and baud.isdigit():
            return dev, int(baud)
        return spec, 57600
    raise ValueError(f"unknown link {spec!r}: use mavlink://HOST:PORT, udpin:HOST:PORT, "
                     f"udpout:HOST:PORT, tcp:HOST:PORT or /dev/DEVICE:BAUD")


MAX_KEY_FILE_BYTES = 1 << 16


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 secret key: a file of exactly 32 bytes is the key itself;
    otherwise its text (stripped) is a passphrase, hashed with SHA-256 (as MAVProxy does).
    LinkError if the file cannot be read or is empty."""
    path = Path(path)
    try:
        data = read_capped(path, MAX_KEY_FILE_BYTES)  # --signing-key /dev/zero never ends
    except OSError as exc:
        raise LinkError(f"cannot read signing key {path}: {exc.strerror or exc}") from None
    if data is None:
        raise LinkError(f"signing key {path} is more than {MAX_KEY_FILE_BYTES >> 10} KiB: "
                        f"not a key or passphrase file")
    if len(data) == 32:
        return data
    text = data.strip()
    if not text:
        raise LinkError(f"signing key {path} is empty")
    return hashlib.sha256(text).digest()
