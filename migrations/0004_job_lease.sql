-- Many workers on one store (issue 16). A running job is held by one worker (`host:pid:nonce`)
-- until `lease_until` (canonical time text); the worker renews the lease while it works, and a
-- job whose lease has run out is claimed again by another worker. Every write a job makes
-- (progress, analyses, constants, its end) checks that the writer still holds it: the pair
-- (worker, attempts) is the fencing token. A job's status may now also be `cancelled`.
-- Jobs running when this migration runs have no lease: the next worker claims them at once.
ALTER TABLE jobs ADD COLUMN worker TEXT;
ALTER TABLE jobs ADD COLUMN lease_until TEXT;
CREATE INDEX jobs_lease ON jobs (status, lease_until);
