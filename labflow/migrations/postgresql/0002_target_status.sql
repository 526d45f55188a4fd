-- Targets get a status: 'planned' (a pose to touch) or 'unplaced' (a contact asked for that
-- no valid pose fitted), with the reason; every older row was a planned pose.
ALTER TABLE targets ADD COLUMN status TEXT NOT NULL DEFAULT 'planned';
ALTER TABLE targets ADD COLUMN reason TEXT;
