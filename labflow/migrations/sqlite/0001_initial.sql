-- The run journal as it was before versioned migrations: a store made then is at this version.
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
    id INTEGER PRIMARY KEY, started REAL NOT NULL, wall_s REAL DEFAULT 0, sim_s REAL DEFAULT 0,
    outcome TEXT DEFAULT 'running');
CREATE TABLE IF NOT EXISTS films (
    batch TEXT NOT NULL, id TEXT NOT NULL, cx REAL, cy REAL, metadata TEXT NOT NULL,
    PRIMARY KEY (batch, id));
CREATE TABLE IF NOT EXISTS film_regions (
    batch TEXT NOT NULL, id TEXT NOT NULL, kind TEXT NOT NULL, frame TEXT NOT NULL,
    shape TEXT NOT NULL, data BLOB NOT NULL, PRIMARY KEY (batch, id));
CREATE TABLE IF NOT EXISTS targets (
    batch TEXT NOT NULL, seq INTEGER NOT NULL, film TEXT NOT NULL, idx INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, yaw REAL NOT NULL,
    PRIMARY KEY (batch, seq), UNIQUE (batch, film, idx));
CREATE TABLE IF NOT EXISTS measurements (
    id INTEGER PRIMARY KEY, batch TEXT NOT NULL, film TEXT NOT NULL, idx INTEGER NOT NULL,
    x REAL, y REAL, yaw REAL, status TEXT NOT NULL, valid INTEGER NOT NULL, reason TEXT,
    fields TEXT NOT NULL, t_sim REAL, t_wall REAL, session INTEGER,
    UNIQUE (batch, film, idx));
CREATE TABLE IF NOT EXISTS arrays (
    measurement INTEGER NOT NULL REFERENCES measurements(id), name TEXT NOT NULL,
    dtype TEXT NOT NULL, shape TEXT NOT NULL, data BLOB NOT NULL,
    PRIMARY KEY (measurement, name));
