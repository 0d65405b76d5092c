-- Whether a constant version comes from an engine finding or is a hypothesis the domain serves
-- with evidence that falls short of a finding (issue 11), and that evidence in words.
-- Versions stored before this migration came from findings or from the initial-pose biases
-- (served on the laser − vision check); they read as 'finding' with no evidence recorded.
ALTER TABLE constant_versions ADD COLUMN status TEXT NOT NULL DEFAULT 'finding';
ALTER TABLE constant_versions ADD COLUMN evidence TEXT NOT NULL DEFAULT '';
