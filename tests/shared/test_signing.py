"""Record signatures: what exactly is signed, which key signed it, and the keys' files refused when unusable."""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from shared.chain import canonical_json
from shared.errors import ConfigError
from shared.signing import (
    canonical_bytes,
    key_id,
    load_public_key,
    load_signer,
    new_key_pair,
    record_doc,
    signature_problem,
)
from tests.services.results.units import store_request


def _keys(tmp_path: Path, name: str = "record-signing") -> tuple[Path, Path]:
    private, public = new_key_pair()
    key, pub = tmp_path / f"{name}.key", tmp_path / f"{name}.pub"
    key.write_bytes(private)
    os.chmod(key, 0o600)
    pub.write_bytes(public)
    return key, pub


def test_the_signature_covers_the_canonical_record_and_names_its_key(tmp_path: Path) -> None:
    key, pub = _keys(tmp_path)
    signer, public = load_signer(key), load_public_key(pub)
    signed = signer.sign(store_request("U1").record)
    assert signed.signature is not None and signed.signature.algorithm == "ed25519"
    assert signed.signature.key_id == key_id(public) and key_id(public).startswith("sha256:")
    doc = json.loads(signed.model_dump_json(indent=2))  # as calibration.json holds it
    assert signature_problem(doc, public) is None
    # exactly these bytes: the object without `signature`, keys sorted, no spaces
    body = {k: v for k, v in doc.items() if k != "signature"}
    assert canonical_bytes(doc) == canonical_json(body).encode() and b": " not in canonical_bytes(doc)
    public.verify(base64.b64decode(signed.signature.value), json.dumps(body, sort_keys=True, separators=(",", ":"),
                                                                        ensure_ascii=False).encode())
    # the order of the keys in the file does not matter, only what they say
    assert signature_problem(dict(reversed(list(doc.items()))), public) is None
    assert canonical_bytes(record_doc(signed)) == canonical_bytes(doc)


def test_any_change_of_a_signed_record_is_found(tmp_path: Path) -> None:
    key, pub = _keys(tmp_path)
    public = load_public_key(pub)
    doc = json.loads(load_signer(key).sign(store_request("U1").record).model_dump_json())
    edited = json.loads(json.dumps(doc))
    edited["accel"]["gain"][0] *= 1.001
    assert signature_problem(edited, public) == ("the signature does not match the record: it was changed after "
                                                 "the solver signed it")
    assert "changed after" in (signature_problem({**doc, "unit_serial": "U2"}, public) or "")
    assert signature_problem({**doc, "signature": None}, public) == "unsigned"
    _, other = _keys(tmp_path, "other")
    assert "signed by another key" in (signature_problem(doc, load_public_key(other)) or "")
    assert "not an ed25519 signature" in (signature_problem({**doc, "signature": {"algorithm": "rsa"}}, public) or "")
    bad_value = {**doc, "signature": {**doc["signature"], "value": "not base64!"}}
    assert "does not match" in (signature_problem(bad_value, public) or "")


def test_a_key_others_may_read_or_of_another_kind_is_refused(tmp_path: Path) -> None:
    key, _ = _keys(tmp_path)
    os.chmod(key, 0o640)
    with pytest.raises(ConfigError, match=r"may be read by others \(mode 640\).*chmod 600"):
        load_signer(key)
    ec_key = ec.generate_private_key(ec.SECP256R1())
    other = tmp_path / "ec.key"
    other.write_bytes(ec_key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    os.chmod(other, 0o600)
    with pytest.raises(ConfigError, match="not an Ed25519 key"):
        load_signer(other)
    with pytest.raises(ConfigError, match="not a PEM public key"):
        load_public_key(key)
    with pytest.raises(ConfigError, match=r"cannot read the record signing key .*signing_key_file"):
        load_signer(tmp_path / "missing.key")
