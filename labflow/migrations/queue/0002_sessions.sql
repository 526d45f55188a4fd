-- Which station ran each session of a campaign's run, so that each measurement (its store row
-- names its session) can be traced to the station that measured it.
CREATE TABLE sessions (
    campaign BIGINT NOT NULL REFERENCES campaigns(id), session BIGINT NOT NULL,
    slide INTEGER NOT NULL, station TEXT NOT NULL, PRIMARY KEY (campaign, session));
