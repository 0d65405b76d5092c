-- Many workers on one store (issue 16). A running job is held by one worker (`host~pidns:pid:nonce`)
-- until `lease_until` (canonical time text); the worker renews the lease while it works, and a
-- job whose lease has run out is claimed again by another worker. Every write a job makes
-- (progress, analyses, constants, its end) checks that the writer still holds it: the pair
-- (worker, attempts) is the fencing token. A job's status may now also be `cancelled`.
-- Jobs running when this migration runs have no lease: the next worker claims them at once.
ALTER TABLE jobs ADD COLUMN worker TEXT;
ALTER TABLE jobs ADD COLUMN lease_until TEXT;
CREATE INDEX jobs_lease ON jobs (status, lease_until);

-- Which constants a job has offered, per group (kind, robot): a job's constant is offered once
-- per group, so an attempt after a takeover re-offers nothing the first one offered, while
-- two groups of one job (say the odometry's and the topological trial's `odometry.gyro_scale`)
-- each offer theirs.
CREATE TABLE job_offers (
    job_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    robot TEXT NOT NULL,
    name TEXT NOT NULL,
    new_version BIGINT,
    PRIMARY KEY (job_id, kind, robot, name)
);
