"""MAVLink 2 signing material shared by the flight link and the ground station.

One reader of the signing key file (:func:`load_key`) and one signing clock
(:func:`signing_timestamp`), so the flight side (:mod:`ads.flight.link`) and the ground
(:mod:`ground.receiver`; it may import ``ads.telemetry`` but never ``ads.flight``, docs/conventions.md) read
the same file the same way and stamp packets on the same epoch. Pure apart from reading the one
file it is given; no clock is read here (the caller passes UNIX time).

Key file format (docs/telemetry.md): 64 hexadecimal characters are the 32-byte key itself; any
other text is a passphrase whose SHA-256 is the key, as MAVProxy's ``signing setup <passphrase>``
does. Whitespace around it is ignored. Text made only of hexadecimal digits is read as a key and
must be exactly 64 of them: 63 or 65 digits are a mistyped key, refused rather than hashed into a
key that silently does not match (a passphrase needs one character that is not a hex digit).

Permissions (POSIX): a key file that group or others may write is refused (anyone could replace
the key); one they may read is accepted with a warning (logger ``ads.telemetry.signing``), since
anyone who can read it can sign commands. ``chmod 600 FILE`` silences both.

The signature check (:func:`check_signature`) replaces pymavlink's on a connection's parser:
pymavlink 2.4.50 records a stream's timestamp *before* it compares the hash, so one forged packet
with a far-future timestamp on a genuine stream's (link id, system, component) would make every
later genuine packet of that stream look replayed. Here the hash is checked first and nothing is
kept from a packet whose signature fails.
"""

from __future__ import annotations

import hashlib
import logging
import os
import stat
import struct
from pathlib import Path

__all__ = ["KEY_BYTES", "SIGNING_EPOCH_UNIX_S", "NEW_STREAM_MAX_AGE", "KeyFileError", "load_key",
           "signing_timestamp", "signature_block", "signature_matches", "check_signature"]

log = logging.getLogger("ads.telemetry.signing")
_HEX = frozenset("0123456789abcdefABCDEF")
_SIGN_TS = struct.Struct("<IH")   # 48-bit signing timestamp, little-endian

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
        The file cannot be read (missing, no permission, not UTF-8), holds only whitespace,
        is writable by group or others, or holds hexadecimal digits only but not 64 of them.
    """
    p = Path(path)
    try:
        mode = os.stat(p).st_mode
    except OSError as exc:
        raise KeyFileError(f"signing key file {p}: cannot read: {exc.strerror or exc}") from None
    if stat.S_ISREG(mode) and mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise KeyFileError(f"signing key file {p}: writable by group or others (mode "
                           f"{stat.S_IMODE(mode):04o}): anyone could replace the key; "
                           f"chmod 600 {p}")
    if stat.S_ISREG(mode) and mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("signing key file %s is readable by group or others (mode %04o): anyone who "
                    "can read it can sign commands; chmod 600 %s", p, stat.S_IMODE(mode), p)
    try:
        text = p.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise KeyFileError(f"signing key file {p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise KeyFileError(f"signing key file {p}: cannot read: not UTF-8 text ({exc.reason})") from None
    if not text:
        raise KeyFileError(f"signing key file {p} is empty")
    if _HEX.issuperset(text):
        if len(text) != 2 * KEY_BYTES:
            raise KeyFileError(f"signing key file {p}: {len(text)} hexadecimal digits, a key is "
                               f"exactly {2 * KEY_BYTES} (a passphrase must hold a character that "
                               f"is not a hex digit)")
        return bytes.fromhex(text)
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


def check_signature(mav, msgbuf, src_system: int, src_component: int) -> bool:
    """MAVLink 2 signature check for a pymavlink parser ``mav`` (install it with
    ``mav.check_signature = types.MethodType(check_signature, mav)``): the same rules as
    pymavlink's (a timestamp must grow per (link id, system, component) stream; a new stream may
    be at most one minute behind ``mav.signing.timestamp``), but the hash is verified first, so a
    packet whose signature fails changes neither the stream's timestamp nor the receiver's."""
    sig = mav.signing
    if not signature_matches(sig.secret_key, msgbuf):
        return False
    tlow, thigh = _SIGN_TS.unpack(bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    prev = sig.stream_timestamps.get(stream)
    if prev is not None and timestamp <= prev:
        return False                      # replayed or reordered
    if prev is None and timestamp + NEW_STREAM_MAX_AGE < sig.timestamp:
        return False                      # a new stream more than a minute in the past
    sig.stream_timestamps[stream] = timestamp
    sig.timestamp = max(sig.timestamp, timestamp)
    return True
