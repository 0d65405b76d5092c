-- The fieldcal store. Portable SQL: the same file runs on SQLite and PostgreSQL (sqlx Any).
-- Times are RFC 3339 UTC strings with nine fraction digits, so they sort as text.
-- Flags are BIGINT 0/1; documents are JSON text.

CREATE TABLE recordings (
    id TEXT PRIMARY KEY,                 -- SHA-256 of the file, hex
    robot TEXT NOT NULL,
    kind TEXT NOT NULL,
    trial_id TEXT NOT NULL,
    start_ns BIGINT,
    end_ns BIGINT,
    size_bytes BIGINT NOT NULL,
    status TEXT NOT NULL,                -- valid | valid_with_warnings
    validation TEXT NOT NULL,            -- the inspect report
    path TEXT NOT NULL,                  -- relative to the data directory
    uploaded_at TEXT NOT NULL
);
CREATE INDEX recordings_robot_kind ON recordings (robot, kind);

CREATE TABLE jobs (
    id TEXT PRIMARY KEY,
    request TEXT NOT NULL,               -- {"recordings": [...]} | {"robot": ...} | {"all": true}
    status TEXT NOT NULL,                -- queued | running | done | failed
    progress DOUBLE PRECISION NOT NULL,  -- 0..1
    stage TEXT NOT NULL,
    attempts BIGINT NOT NULL,
    result TEXT,                         -- per group: analysed / failed, per recording errors
    error TEXT,
    created_at TEXT NOT NULL,
    updated_at TEXT NOT NULL
);
CREATE INDEX jobs_status ON jobs (status, created_at);

-- One immutable row per version of one scalar constant of one robot.
CREATE TABLE constant_versions (
    robot TEXT NOT NULL,
    name TEXT NOT NULL,
    version BIGINT NOT NULL,
    value DOUBLE PRECISION NOT NULL,
    ci95_low DOUBLE PRECISION NOT NULL,
    ci95_high DOUBLE PRECISION NOT NULL,
    valid_from TEXT NOT NULL,
    valid_for TEXT NOT NULL,             -- the trial design it came from
    provenance TEXT NOT NULL,            -- recordings, engine version, parameters, job id
    PRIMARY KEY (robot, name, version)
);

-- Every re-estimate of a constant, whether it moved beyond its interval or not.
CREATE TABLE drift (
    robot TEXT NOT NULL,
    name TEXT NOT NULL,
    job_id TEXT NOT NULL,
    previous_version BIGINT,
    previous_value DOUBLE PRECISION,
    new_value DOUBLE PRECISION NOT NULL,
    new_ci95_low DOUBLE PRECISION NOT NULL,
    new_ci95_high DOUBLE PRECISION NOT NULL,
    moved BIGINT NOT NULL,
    new_version BIGINT,
    at TEXT NOT NULL,
    PRIMARY KEY (robot, name, job_id)
);

-- The full analysis document of one (robot, kind) group in one job.
CREATE TABLE analyses (
    id TEXT PRIMARY KEY,
    job_id TEXT NOT NULL,
    robot TEXT NOT NULL,
    kind TEXT NOT NULL,
    document TEXT NOT NULL,
    tables TEXT NOT NULL,                -- {"name": "relative path"}
    created_at TEXT NOT NULL
);
CREATE INDEX analyses_robot_kind ON analyses (robot, kind, created_at);

CREATE TABLE findings (
    analysis_id TEXT NOT NULL,
    effect TEXT NOT NULL,
    job_id TEXT NOT NULL,
    robot TEXT NOT NULL,
    kind TEXT NOT NULL,
    parameters TEXT NOT NULL,
    ci95 TEXT NOT NULL,
    gain_pct DOUBLE PRECISION NOT NULL,
    cause TEXT NOT NULL,
    evidence TEXT NOT NULL,
    created_at TEXT NOT NULL,
    PRIMARY KEY (analysis_id, effect)
);
