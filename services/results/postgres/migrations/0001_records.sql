-- The record database, version 1: every line's results index, the digests of the files filed with each unit,
-- and the audit trails of the consoles. The files themselves stay on each line's disk: `stores` says where.

-- One row per results service (its line): the host and results directory its units' folders are in.
CREATE TABLE stores (
    line TEXT PRIMARY KEY,
    host TEXT NOT NULL,
    out TEXT NOT NULL,
    since TEXT NOT NULL
);

-- One row per filed unit, as index.sqlite's: each line's rows are a chain of their own (seq from 1, prev, hash).
CREATE TABLE calibrations (
    store TEXT NOT NULL REFERENCES stores (line),
    seq BIGINT NOT NULL,
    unit_serial TEXT NOT NULL,
    run_id TEXT NOT NULL,
    station TEXT NOT NULL,
    line TEXT NOT NULL,
    verdict TEXT NOT NULL,
    ended_at TEXT NOT NULL,
    path TEXT NOT NULL,
    stored_at TEXT NOT NULL,
    digests TEXT NOT NULL,
    prev TEXT NOT NULL,
    hash TEXT NOT NULL,
    PRIMARY KEY (store, seq),
    UNIQUE (store, unit_serial, run_id)
);
CREATE INDEX calibrations_unit ON calibrations (unit_serial);
CREATE INDEX calibrations_ended ON calibrations (ended_at);

-- The sha256 of every file filed with a unit, the plots drawn later included (outside the chain).
CREATE TABLE files (
    store TEXT NOT NULL,
    unit_serial TEXT NOT NULL,
    run_id TEXT NOT NULL,
    name TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    PRIMARY KEY (store, unit_serial, run_id, name)
);

-- The audit rows, as audit.sqlite's: each line's trail a chain of its own.
CREATE TABLE audit (
    trail TEXT NOT NULL,
    seq BIGINT NOT NULL,
    at TEXT NOT NULL,
    "user" TEXT NOT NULL,
    role TEXT NOT NULL,
    source TEXT NOT NULL,
    action TEXT NOT NULL,
    target TEXT NOT NULL,
    outcome TEXT NOT NULL,
    detail TEXT NOT NULL,
    prev TEXT NOT NULL,
    hash TEXT NOT NULL,
    PRIMARY KEY (trail, seq)
);
CREATE INDEX audit_at ON audit (trail, at);
CREATE INDEX audit_user ON audit (trail, "user");

-- Rows are only ever added: a change or a removal is refused, whoever asks (the chains show one made anyway).
CREATE FUNCTION linecal_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'the % is append-only: rows are never %', TG_ARGV[0],
        CASE TG_OP WHEN 'UPDATE' THEN 'changed' ELSE 'removed' END;
END
$$;
CREATE TRIGGER calibrations_append_only BEFORE UPDATE OR DELETE ON calibrations
    FOR EACH ROW EXECUTE FUNCTION linecal_append_only('results index');
CREATE TRIGGER calibrations_no_truncate BEFORE TRUNCATE ON calibrations
    FOR EACH STATEMENT EXECUTE FUNCTION linecal_append_only('results index');
CREATE TRIGGER audit_append_only BEFORE UPDATE OR DELETE ON audit
    FOR EACH ROW EXECUTE FUNCTION linecal_append_only('audit trail');
CREATE TRIGGER audit_no_truncate BEFORE TRUNCATE ON audit
    FOR EACH STATEMENT EXECUTE FUNCTION linecal_append_only('audit trail');
