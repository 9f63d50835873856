"""MAVLink 2 signing material shared by the flight link and the ground station.

One reader of the signing key file (:func:`load_key`) and one signing clock
(:func:`signing_timestamp`), so the flight side (:mod:`ads.flight.link`) and the ground
(:mod:`ground.receiver`; it may import ``ads.telemetry`` but never ``ads.flight``, docs/conventions.md) read
the same file the same way and stamp packets on the same epoch. Pure apart from reading the one
file it is given; no clock is read here (the caller passes UNIX time).

Key file format (docs/telemetry.md): 64 hexadecimal characters are the 32-byte key itself; any
other text is a passphrase whose SHA-256 is the key, as MAVProxy's ``signing setup <passphrase>``
does. Whitespace around it is ignored.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["KEY_BYTES", "SIGNING_EPOCH_UNIX_S", "NEW_STREAM_MAX_AGE", "KeyFileError", "load_key",
           "signing_timestamp", "signature_block", "signature_matches"]

KEY_BYTES = 32
# MAVLink 2 signing timestamps count 10 us units since 2015-01-01 00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400
# A new stream's first timestamp may be at most one minute behind the receiver's (the MAVLink 2
# signing rules; pymavlink's 6000 * 1000), in timestamp units.
NEW_STREAM_MAX_AGE = 60 * 100_000


class KeyFileError(ValueError):
    """The signing key file is missing, unreadable or empty (bad configuration: raised, and the
    message names the file)."""


def load_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 signing key from the key file ``path`` (format in the module
    docstring).

    Raises
    ------
    KeyFileError
        The file cannot be read (missing, no permission, not UTF-8) or holds only whitespace.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise KeyFileError(f"signing key file {p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise KeyFileError(f"signing key file {p}: cannot read: not UTF-8 text ({exc.reason})") from None
    if not text:
        raise KeyFileError(f"signing key file {p} is empty")
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass     # 64 characters that are not hex: a passphrase like any other
    return hashlib.sha256(text.encode("utf-8")).digest()


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC) of UNIX time ``unix_s`` (s);
    0 for any time before that epoch (a board whose clock was never set)."""
    return int((max(unix_s, SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * 1e5)


def signature_block(frame: bytes) -> tuple[int, int] | None:
    """``(link_id, timestamp)`` of a signed MAVLink 2 frame (the 13-byte block at its end:
    link id, 48-bit little-endian timestamp, 6-byte signature), or None if ``frame`` is not a
    signed MAVLink 2 frame."""
    if len(frame) < 10 + 13 or frame[0] != 0xFD or not frame[2] & 0x01:
        return None
    return frame[-13], int.from_bytes(frame[-12:-6], "little")


def signature_matches(key: bytes, frame: bytes) -> bool:
    """True if the signature of the signed MAVLink 2 ``frame`` is the one ``key`` makes: the first
    6 bytes of SHA-256(key + the frame up to the signature), which covers the header, payload,
    CRC, link id and timestamp."""
    return hashlib.sha256(key + bytes(frame[:-6])).digest()[:6] == bytes(frame[-6:])
