"""Protocol 1.0 packet framing, as the servos see it: `FF FF ID LEN INST PARAMS CHK` in,
`FF FF ID LEN ERR PARAMS CHK` out.

`PacketParser` cuts the received bytes into instruction packets (`Packet`), `encode_packet` builds
a packet of either kind, `checksum` is the one both carry, and `split_sync_write` turns a
SYNC_WRITE into the WRITEs it stands for."""

from __future__ import annotations

from dataclasses import dataclass

from hexbot.drivers.ax12 import WRITE


@dataclass(frozen=True)
class Packet:
    """One instruction packet as the servos received it."""

    servo_id: int
    instruction: int
    params: bytes
    checksum_ok: bool

    @property
    def size(self) -> int:
        """Bytes on the wire: header (2), ID, LEN, INST, params, checksum."""
        return len(self.params) + 6


def checksum(body: bytes) -> int:
    """Protocol 1.0 checksum of ID, LEN, INST/ERR and the params."""
    return ~sum(body) & 0xFF


def encode_packet(servo_id: int, code: int, params: bytes = b"") -> bytes:
    """An instruction (code = INST) or status (code = error byte) packet, checksum included."""
    body = bytes([servo_id, len(params) + 2, code]) + params
    return b"\xff\xff" + body + bytes([checksum(body)])


class PacketParser:
    """Cuts a byte stream into instruction packets, resynchronising after garbage.

    A bad header (not FF FF, or ID 0xFF) or an impossible length drops one byte and the scan
    starts again, so a good packet right after noise is still found. A packet with a bad
    checksum is consumed whole and reported, because the servo answers it with the checksum
    error bit.
    """

    def __init__(self):
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        """Add received bytes; return the packets completed by them."""
        self._buffer += data
        packets = []
        while (packet := self._next_packet()) is not None:
            packets.append(packet)
        return packets

    def _next_packet(self) -> Packet | None:
        buffer = self._buffer
        while len(buffer) >= 4:
            if buffer[0] != 0xFF or buffer[1] != 0xFF or buffer[2] == 0xFF or buffer[3] < 2:
                del buffer[0]
                continue
            size = buffer[3] + 4
            if len(buffer) < size:
                return None
            raw = bytes(buffer[:size])
            del buffer[:size]
            return Packet(raw[2], raw[4], raw[5:-1], raw[-1] == checksum(raw[2:-1]))
        return None


def split_sync_write(packet: Packet) -> list[Packet]:
    """A SYNC_WRITE is one WRITE per listed servo: `addr len (id data[len])...`."""
    if not packet.checksum_ok or len(packet.params) < 2:
        return []
    address, length, entries = packet.params[0], packet.params[1], packet.params[2:]
    step = length + 1
    if length == 0 or len(entries) % step:
        return []  # malformed: a broadcast cannot be answered, so nobody applies it
    return [
        Packet(entries[i], WRITE, bytes([address]) + entries[i + 1 : i + step], True)
        for i in range(0, len(entries), step)
    ]
