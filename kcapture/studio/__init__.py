"""The studio: `kcapture agent` on every sensor PC, `kcapture capture` and `kcapture run --studio`
on the server. control (the authenticated TCP channel), config (studio.yaml), agent and jobs (the
sensor PC), client, capture, staging and truth (the server)."""
