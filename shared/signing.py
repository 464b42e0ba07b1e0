"""Records nobody can quietly edit: the solver signs each calibration record with the line's Ed25519 key.

**What is signed.** A record's canonical bytes: its JSON object (as ``CalibrationRecord.model_dump_json``
writes it, or as ``calibration.json`` holds it) without the ``signature`` member, written as
``shared.chain.canonical_json`` writes any object (keys sorted at every level, no spaces, UTF-8, numbers as
Python's ``json`` writes them), encoded UTF-8. The signature is Ed25519 (RFC 8032) over those bytes, stored
in the record as ``signature = {algorithm: "ed25519", key_id, value}``: ``value`` the 64 bytes in base64,
``key_id`` ``sha256:`` and the SHA-256 (hex) of the raw 32-byte public key, so a verifier sees which key
signed and a record signed by another key is named as such, not merely "bad".

**Where the keys are.** ``linecal deploy certs`` writes the private key ``record-signing.key`` (PKCS#8 PEM,
0600; the solver's ``signing_key_file``) and the public key ``record-signing.pub`` (SubjectPublicKeyInfo
PEM; the results service's ``record_public_key_file``, read by ``linecal results verify``).

A record whose solver had no key is written with ``"signature": null``: unsigned, and saying so.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.chain import canonical_json
from shared.errors import ConfigError
from shared.records import CalibrationRecord, RecordSignature

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

#: The files ``linecal deploy certs`` writes.
PRIVATE_KEY_FILE = "record-signing.key"
PUBLIC_KEY_FILE = "record-signing.pub"
ALGORITHM = "ed25519"


def _crypto() -> Any:
    """The ``cryptography`` package's Ed25519 and serialization modules (a server dependency; a station PC
    does not sign anything and does not need it)."""
    try:
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError as exc:
        raise ConfigError("signing records needs the `cryptography` package, part of the server profile: install "
                          "linecal[server] (pip install 'linecal[server]')") from exc
    return serialization, ed25519


def canonical_bytes(doc: dict[str, Any]) -> bytes:
    """What a signature covers: the record's JSON object without ``signature``, canonical, UTF-8."""
    return canonical_json({k: v for k, v in doc.items() if k != "signature"}).encode("utf-8")


def record_doc(record: CalibrationRecord) -> dict[str, Any]:
    """The record as its JSON file holds it (what a verifier reads back), as a plain object."""
    doc: dict[str, Any] = json.loads(record.model_dump_json())
    return doc


def key_id(public: Ed25519PublicKey) -> str:
    serialization, _ = _crypto()
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return "sha256:" + hashlib.sha256(raw).hexdigest()


@dataclass(frozen=True)
class RecordSigner:
    """The solver's private key: signs records."""

    key: Ed25519PrivateKey
    key_id: str

    def sign(self, record: CalibrationRecord) -> CalibrationRecord:
        """The record with its signature (any signature it had is replaced: it is not part of what is signed)."""
        unsigned = record.model_copy(update={"signature": None})
        value = self.key.sign(canonical_bytes(record_doc(unsigned)))
        return record.model_copy(update={"signature": RecordSignature(
            key_id=self.key_id, value=base64.b64encode(value).decode("ascii"))})


def _read_pem(path: Path, what: str, config_key: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read the {what} {path}: {exc.strerror}; `linecal deploy certs` writes it (set "
                          f"`{config_key}` to where it was installed)") from exc


def load_signer(path: Path) -> RecordSigner:
    """The solver's key from ``path`` (``record-signing.key``); refused if others may read it or it is not an
    Ed25519 private key."""
    serialization, ed25519 = _crypto()
    data = _read_pem(path, "record signing key", "signing_key_file")
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise ConfigError(f"the record signing key {path} may be read by others (mode {mode:o}); whoever reads it "
                          f"can sign records as the line's solver: `chmod 600 {path}`")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{path} is not a PEM private key ({exc}); give the {PRIVATE_KEY_FILE} that `linecal "
                          "deploy certs` wrote") from exc
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise ConfigError(f"{path} holds a {type(key).__name__}, not an Ed25519 key; give the {PRIVATE_KEY_FILE} "
                          "that `linecal deploy certs` wrote")
    return RecordSigner(key, key_id(key.public_key()))


def load_public_key(path: Path) -> Ed25519PublicKey:
    """The line's public record key from ``path`` (``record-signing.pub``)."""
    serialization, ed25519 = _crypto()
    data = _read_pem(path, "line's public record key", "record_public_key_file")
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{path} is not a PEM public key ({exc}); give the {PUBLIC_KEY_FILE} that `linecal "
                          "deploy certs` wrote") from exc
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise ConfigError(f"{path} holds a {type(key).__name__}, not an Ed25519 key; give the {PUBLIC_KEY_FILE} "
                          "that `linecal deploy certs` wrote")
    public: Ed25519PublicKey = key
    return public


def new_key_pair() -> tuple[bytes, bytes]:
    """A new Ed25519 key pair as PEM: (private PKCS#8, public SubjectPublicKeyInfo)."""
    serialization, ed25519 = _crypto()
    key = ed25519.Ed25519PrivateKey.generate()
    private = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
    public = key.public_key().public_bytes(serialization.Encoding.PEM,
                                           serialization.PublicFormat.SubjectPublicKeyInfo)
    return private, public


def signature_problem(doc: Any, public: Ed25519PublicKey) -> str | None:
    """Why a record's JSON object (as read from its file) does not carry a good signature by ``public``:
    ``"unsigned"`` when it has none, another sentence when it is bad; ``None`` when it is good."""
    from cryptography.exceptions import InvalidSignature

    if not isinstance(doc, dict):
        return "the file is not a JSON object"
    sig = doc.get("signature")
    if sig is None:
        return "unsigned"
    if not isinstance(sig, dict) or sig.get("algorithm") != ALGORITHM or not isinstance(sig.get("value"), str):
        return f"its signature is not an {ALGORITHM} signature linecal reads"
    if sig.get("key_id") != key_id(public):
        return (f"signed by another key ({sig.get('key_id')!r}), not the line's ({key_id(public)}): a record of "
                "another line, or signed with a key that is not this line's")
    try:
        value = base64.b64decode(sig["value"], validate=True)
        public.verify(value, canonical_bytes(doc))
    except (binascii.Error, InvalidSignature, ValueError, TypeError):
        return "the signature does not match the record: it was changed after the solver signed it"
    return None

