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
    f.chmod(0o600)
    assert load_key(f) == KEY


@pytest.mark.parametrize("text", ["correct horse battery staple", "z" * 64, KEY.hex()[:-1] + "g"])
def test_anything_else_is_a_passphrase_hashed_with_sha256(tmp_path, text):
    # MAVProxy's `signing setup <passphrase>`; 64 characters that are not all hex are one too
    f = tmp_path / "k.txt"
    f.write_text(text + "\n")
    f.chmod(0o600)
    assert load_key(f) == hashlib.sha256(text.encode()).digest()


@pytest.mark.parametrize("digits", [63, 65, 62, 128])
def test_hex_digits_that_are_not_64_are_a_mistyped_key_not_a_passphrase(tmp_path, digits):
    f = tmp_path / "k.hex"
    f.write_text((KEY.hex() * 2)[:digits] + "\n")
    f.chmod(0o600)
    with pytest.raises(KeyFileError) as exc:
        load_key(f)
    msg = str(exc.value)
    assert str(f) in msg and f"{digits} hexadecimal digits" in msg and "exactly 64" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("mode", [0o666, 0o620, 0o602, 0o777])
def test_a_key_file_others_may_write_is_refused(tmp_path, mode):
    f = tmp_path / "k.hex"
    f.write_text(KEY.hex())
    f.chmod(mode)
    with pytest.raises(KeyFileError) as exc:
        load_key(f)
    assert str(f) in str(exc.value) and f"{mode:04o}" in str(exc.value) and "chmod 600" in str(exc.value)


@pytest.mark.parametrize("mode,warned", [(0o644, True), (0o640, True), (0o604, True),
                                         (0o600, False), (0o400, False)])
def test_a_key_file_others_may_read_is_used_with_a_warning(tmp_path, caplog, mode, warned):
    f = tmp_path / "k.hex"
    f.write_text(KEY.hex())
    f.chmod(mode)
    with caplog.at_level("WARNING", logger="ads.telemetry.signing"):
        assert load_key(f) == KEY
    text = " ".join(r.getMessage() for r in caplog.records)
    assert (str(f) in text and "readable by group or others" in text) == warned


def test_the_permission_warning_reaches_stderr_of_ads_fly(tmp_path):
    """The warning is loud where the key is used: ``ads fly`` with a 0644 key file prints it
    (the run then fails on a missing serial port, after the key was read)."""
    import subprocess
    import sys

    f = tmp_path / "k.hex"
    f.write_text(KEY.hex())
    f.chmod(0o644)
    r = subprocess.run([sys.executable, "-m", "ads", "fly", "--log-dir", str(tmp_path / "raw"),
                        "--set", f"link.signing_key_file={f}", "--set", "can.spec=can:virtual:k",
                        "--set", "serial.port=/dev/nonexistent-tty"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2
    assert f"signing key file {f} is readable by group or others (mode 0644)" in r.stderr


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
