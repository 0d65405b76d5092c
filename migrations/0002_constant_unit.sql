-- The unit of each constant version (from its key's unit suffix: `_m`, `_pct`, `_deg`, ...).
-- Versions stored before this migration have an empty unit.
ALTER TABLE constant_versions ADD COLUMN unit TEXT NOT NULL DEFAULT '';
