"""Rows chained by hash, and the canonical JSON they (and signed records) are hashed as.

A chained row's ``hash`` is the SHA-256 (hex) of the previous row's hash (``GENESIS``, 64 zeros, for the first)
followed by the row's canonical JSON: every field but ``hash``, keys sorted at every level, no spaces
(``separators=(",", ":")``), text as UTF-8 (``ensure_ascii=False``), numbers as Python's ``json`` writes them
(the shortest text that reads back as the same float). A row changed, removed or put in between breaks the
chain from there on; ``walk`` names the first row that does not follow. What a chain cannot show by itself is
a tail cut off, or a writer who rewrites every hash from the changed row on: keep the head elsewhere for the
first; the second needs a signature (``shared.signing``) or a head kept elsewhere. ``walk`` stops at the first
row that does not follow; ``breaks`` names every one.

The audit trail (``services.results.audit``) and the results index (``services.results.index``) both chain
their rows this way.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

#: The ``prev`` of the first row.
GENESIS = "0" * 64


def canonical_json(body: dict[str, Any]) -> str:
    """The one text of a JSON object that is hashed or signed (see the module's text)."""
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def chain_hash(prev: str, body: dict[str, Any]) -> str:
    """SHA-256 (hex) of the previous row's hash followed by this row's canonical JSON."""
    return hashlib.sha256((prev + canonical_json(body)).encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class Link:
    """One chained row as it is read back: its number, what it says the previous hash was, its own hash, and
    the fields that were hashed (every field but ``hash``, ``seq`` and ``prev`` included)."""

    seq: int
    prev: str
    hash: str
    body: dict[str, Any]


@dataclass(frozen=True)
class ChainCheck:
    rows: int
    #: The first row that does not follow from the one before it (None: the whole chain holds).
    broken_at: int | None
    reason: str
    #: The last good row's number and hash (keep them elsewhere to see a tail cut off later).
    head_seq: int
    head_hash: str

    @property
    def ok(self) -> bool:
        return self.broken_at is None


def _problem(link: Link, prev: str, seq: int) -> str:
    """Why ``link`` does not follow the row ``seq`` whose hash is ``prev`` ("" when it does)."""
    if link.seq != seq + 1:
        return f"row {seq + 1} is missing (the next row is {link.seq})"
    if link.prev != prev:
        if seq == 0:
            return f"row {link.seq} does not start the chain: its prev is not the 64 zeros a first row has"
        return f"row {link.seq} does not follow row {seq}: its prev is not that row's hash"
    if chain_hash(link.prev, link.body) != link.hash:
        return f"row {link.seq} was changed after it was written: its hash does not match"
    return ""


def walk(links: Iterable[Link]) -> ChainCheck:
    """Walk a chain in ``seq`` order: numbers without gaps from 1, each row's ``prev`` the hash of the one before
    it, each ``hash`` its own. Stops at the first row that does not follow."""
    prev, seq, count = GENESIS, 0, 0
    for link in links:
        count += 1
        problem = _problem(link, prev, seq)
        if problem:
            return ChainCheck(count, link.seq, problem, seq, prev)
        prev, seq = link.hash, link.seq
    return ChainCheck(count, None, "", seq, prev)


def breaks(links: Iterable[Link]) -> Iterator[tuple[Link, str]]:
    """Every row that does not follow the one before it, and why, walking on past each (a row deleted in the
    middle is one break, not a broken rest of the chain). ``walk`` stops at the first instead."""
    prev, seq = GENESIS, 0
    for link in links:
        problem = _problem(link, prev, seq)
        if problem:
            yield link, problem
        prev, seq = link.hash, link.seq
