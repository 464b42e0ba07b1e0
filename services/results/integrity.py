"""What ``linecal results verify`` checks of a results directory: that nothing was changed since filing.

* **The index chain** (``services.results.index``): every row follows from the one before it; a row deleted,
  reordered or edited is a chain break at that row. With a head kept from an earlier verify (``--head
  SEQ:HASH``) a tail cut off or rewritten shows too.
* **Each record's file**: ``calibration.json`` is where its row says, with the sha256 the row kept, and
  names the row's unit and run.
* **Each record's signature** (``shared.signing``): made by the line's key over the record as it is now. A
  record edited together with its digest and the chain (everything a writer of the results disk can redo)
  still fails here: only the solver's key signs.
* **The other files**: datasets and plots against their kept digests; files and unit folders nobody filed.

Each problem names the unit and run (``Finding``); the record passes only when it has none.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from services.results.index import ChainedRow
from services.results.unit_folder import RECORD_FILE
from shared.chain import GENESIS, breaks

if TYPE_CHECKING:
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def recorded(name: str) -> bool:
    """Files of a unit directory that are part of its record (hidden marks and temporaries are not)."""
    return not name.startswith(".")


@dataclass(frozen=True)
class FileProblem:
    """A unit's file that differs from what was filed: ``changed`` (other bytes), ``removed`` (filed, now
    missing), ``added`` (present, never filed), ``unrecorded`` (a unit filed before digests were kept)."""

    kind: Literal["changed", "removed", "added", "unrecorded"]
    path: str  # relative to the results directory


@dataclass(frozen=True)
class FileAudit:
    problems: list[FileProblem]
    units: int  # unit directories in the index
    files: int  # files whose digest matched


def _filed(row: ChainedRow, kept: dict[tuple[str, str], dict[str, str]]) -> dict[str, str] | None:
    """The digests a row's files are held to: the chained ones filed with it, and the plots' kept since."""
    chained = row.filed()
    extra = kept.get((row.unit_serial, row.run_id), {})
    if not chained and not extra:
        return None
    return {**extra, **(chained or {})}  # the chain's digest wins over one edited in ``files``


def audit_files(out: Path, rows: list[ChainedRow], kept: dict[tuple[str, str], dict[str, str]]) -> FileAudit:
    """Every indexed unit's files against the digests kept when they were filed; unit directories the index
    does not know have their files ``added``."""
    problems: list[FileProblem] = []
    matched = 0
    indexed: set[str] = set()
    for row in rows:
        rel = row.path
        indexed.add(rel)
        unit = out / rel
        filed = _filed(row, kept)
        present = {p.name: p for p in unit.iterdir() if p.is_file() and recorded(p.name)} if unit.is_dir() else {}
        if filed is None:
            problems.append(FileProblem("unrecorded", rel))
            continue
        for name in sorted(filed.keys() | present.keys()):
            where = f"{rel}/{name}"
            if name not in present:
                problems.append(FileProblem("removed", where))
            elif name not in filed:
                problems.append(FileProblem("added", where))
            elif sha256_hex(present[name].read_bytes()) != filed[name]:
                problems.append(FileProblem("changed", where))
            else:
                matched += 1
    for unit in sorted(p for p in out.glob("*/*") if p.is_dir() and recorded(p.name)):
        rel = str(unit.relative_to(out))
        if rel not in indexed:
            problems += [FileProblem("added", f"{rel}/{p.name}") for p in sorted(unit.iterdir())
                         if p.is_file() and recorded(p.name)]
    return FileAudit(problems, len(rows), matched)


#: What is wrong with a record: its ``signature`` (bad, or by another key), ``unsigned``, its file's ``digest``
#: against its index row, ``chain`` (its index row does not follow), its file ``missing``, ``file`` (another
#: of its files changed, removed or added), ``unindexed`` (a unit folder with no index row), ``head`` (the
#: head kept from before is gone or rewritten).
Kind = Literal["signature", "unsigned", "digest", "chain", "missing", "file", "unindexed", "head"]


@dataclass(frozen=True)
class Finding:
    serial: str
    run_id: str
    kind: Kind
    detail: str

    def line(self) -> str:
        who = f"unit {self.serial} run {self.run_id}" if self.serial else "index"
        return f"{who}: {self.kind}: {self.detail}"


@dataclass(frozen=True)
class VerifyReport:
    findings: list[Finding]
    records: int
    signed: int
    unsigned: int
    head_seq: int
    head_hash: str

    def bad(self, allow_unsigned: bool) -> list[Finding]:
        return [f for f in self.findings if not (allow_unsigned and f.kind == "unsigned")]


def _chain_findings(rows: list[ChainedRow]) -> tuple[list[Finding], int, str]:
    """Every row that does not follow the one before it (each break named, not only the first), and the head."""
    by_seq = {r.seq: r for r in rows}
    found = [Finding(by_seq[link.seq].unit_serial, by_seq[link.seq].run_id, "chain",
                     f"chain break at row {link.seq}: {why}") for link, why in breaks(r.link() for r in rows)]
    return found, (rows[-1].seq if rows else 0), (rows[-1].hash if rows else GENESIS)


def _record_findings(out: Path, row: ChainedRow, key: Ed25519PublicKey | None) -> tuple[list[Finding], str]:
    """The record file of one row: there, as filed, of this unit and run, signed by the line's key. Also
    returns ``signed``, ``unsigned`` or ``""`` (not read)."""
    from shared.signing import signature_problem

    def finding(kind: Kind, detail: str) -> Finding:
        return Finding(row.unit_serial, row.run_id, kind, detail)

    path = out / row.path / RECORD_FILE
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return [finding("missing", f"{row.path}/{RECORD_FILE} is missing (index row {row.seq} names it)")], ""
    except OSError as exc:
        return [finding("missing", f"{row.path}/{RECORD_FILE} cannot be read: {exc.strerror}")], ""
    found: list[Finding] = []
    filed = (row.filed() or {}).get(RECORD_FILE)
    if filed is None:
        found.append(finding("digest", f"index row {row.seq} kept no digest of {RECORD_FILE} (filed before "
                                       "digests were kept)"))
    elif sha256_hex(data) != filed:
        found.append(finding("digest", f"{row.path}/{RECORD_FILE} changed since filing: its sha256 is not the one "
                                       f"index row {row.seq} kept"))
    try:
        doc = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        found.append(finding("signature", f"{row.path}/{RECORD_FILE} is not JSON: no signature can be checked"))
        return found, ""
    if isinstance(doc, dict) and (doc.get("unit_serial"), doc.get("run_id")) != (row.unit_serial, row.run_id):
        found.append(finding("digest", f"{row.path}/{RECORD_FILE} is the record of unit {doc.get('unit_serial')!r} "
                                       f"run {doc.get('run_id')!r}, not of its index row {row.seq}"))
    if isinstance(doc, dict) and doc.get("signature") is None:
        found.append(finding("unsigned", "the record carries no signature (its solver had no signing key, or it "
                                         "was filed before records were signed)"))
        return found, "unsigned"
    if key is None:
        found.append(finding("signature", "signed, but no public key was given to check it: --public-key FILE"))
        return found, "signed"
    problem = signature_problem(doc, key)
    if problem is not None:
        found.append(finding("signature", problem))
    return found, "signed"


def check(out: Path, rows: list[ChainedRow], kept: dict[tuple[str, str], dict[str, str]],
          key: Ed25519PublicKey | None, head: tuple[int, str] | None = None) -> VerifyReport:
    """Everything ``linecal results verify`` checks (see the module's text), every problem found."""
    findings, head_seq, head_hash = _chain_findings(rows)
    if head is not None:
        at = next((r for r in rows if r.seq == head[0]), None)
        if at is None or at.hash != head[1]:
            what = "is gone (rows were cut off)" if at is None else "has another hash (rewritten)"
            findings.append(Finding("", "", "head", f"row {head[0]} of the head kept {what}; the index now ends at "
                                                    f"row {head_seq}"))
    signed = unsigned = 0
    by_path = {r.path: r for r in rows}
    for row in rows:
        mine, state = _record_findings(out, row, key)
        findings += mine
        signed += state == "signed"
        unsigned += state == "unsigned"
    for p in audit_files(out, rows, kept).problems:
        rel, _, name = p.path.rpartition("/") if p.kind != "unrecorded" else (p.path, "", "")
        owner = by_path.get(rel)
        if owner is None:  # a unit folder the index does not know: its row was deleted, or it was never filed
            serial, _, run_id = rel.partition("/")
            if not any(f.kind == "unindexed" and f.serial == serial and f.run_id == run_id for f in findings):
                findings.append(Finding(serial, run_id, "unindexed", f"{rel} has no index row (the row was "
                                                                     "deleted, or the folder was never filed)"))
        elif name != RECORD_FILE:  # the record file's own problems are named above
            what = "no digests kept (filed before they were)" if p.kind == "unrecorded" else "since filing"
            findings.append(Finding(owner.unit_serial, owner.run_id, "file", f"{p.kind}: {p.path} ({what})"))
    return VerifyReport(findings, len(rows), signed, unsigned, head_seq, head_hash)
