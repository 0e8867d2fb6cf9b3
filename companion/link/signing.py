"""MAVLink 2 signing keys and their set-up on a pymavlink MAVLink object.

The key file holds 64 hex digits, or 32 raw bytes, or a passphrase whose SHA-256 is the key
(MAVProxy's ``signing setup PASSPHRASE``), the same rule as the SITL's ``--signing-key``.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from companion.link.errors import LinkConfigError

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z


def read_signing_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path``; :class:`LinkConfigError` if unreadable or empty."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise LinkConfigError(f"signing key file {path}: {exc.strerror}") from None
    text = raw.decode(errors="ignore").strip()
    if len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text)
    if len(raw) == 32:
        return raw
    if not text:
        raise LinkConfigError(f"signing key file {path} is empty")
    return hashlib.sha256(text.encode()).digest()


def enable_signing(
    mav: mavlink.MAVLink, key: bytes, link_id: int, accept_unsigned: bool = False
) -> None:
    """Sign everything ``mav`` sends; drop unsigned input unless ``accept_unsigned``.

    The signing timestamp starts from the wall clock (10 us units since 2015), as the
    MAVLink 2 signing protocol requires; pymavlink then keeps it increasing.
    """
    if len(key) != 32:
        raise LinkConfigError(f"signing key must be 32 bytes, got {len(key)}")
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)
    mav.signing.allow_unsigned_callback = (lambda _mav, _msg_id: True) if accept_unsigned else None
