"""The one signing key-file reader (flight and ground) and the signing clock."""

from __future__ import annotations

import hashlib

import pytest

from ads.telemetry.signing import (SIGNING_EPOCH_UNIX_S, KeyFileError, load_key,
                                   signing_timestamp)

KEY = bytes(range(32))


def test_64_hex_characters_are_the_key_itself(tmp_path):
    f = tmp_path / "k.hex"
    f.write_text("  " + KEY.hex().upper() + "\n")      # case and surrounding whitespace ignored
    assert load_key(f) == KEY


@pytest.mark.parametrize("text", ["correct horse battery staple", "z" * 64, KEY.hex()[:-1]])
def test_anything_else_is_a_passphrase_hashed_with_sha256(tmp_path, text):
    # MAVProxy's `signing setup <passphrase>`; 64 characters that are not hex, and 63 hex
    # digits, are passphrases too
    f = tmp_path / "k.txt"
    f.write_text(text + "\n")
    assert load_key(f) == hashlib.sha256(text.encode()).digest()


@pytest.mark.parametrize("content,message", [(None, "cannot read"), (b"  \n\t", "is empty"),
                                             (b"\xff\xfe\x00key", "not UTF-8")])
def test_a_bad_key_file_is_a_clear_error_naming_it(tmp_path, content, message):
    f = tmp_path / "signing.key"
    if content is not None:
        f.write_bytes(content)
    with pytest.raises(KeyFileError, match=message) as exc:
        load_key(f)
    assert str(f) in str(exc.value)
    assert isinstance(exc.value, ValueError)     # callers that catch ValueError still do


def test_signing_timestamp_counts_10_us_from_2015():
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S) == 0
    assert signing_timestamp(SIGNING_EPOCH_UNIX_S + 1.5) == 150_000
    assert signing_timestamp(0.0) == 0          # a clock never set: not negative
