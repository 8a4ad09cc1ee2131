"""Jobs: specs (TOML), the stage runner (skip-if-done, locks, heartbeat, events), the queue and its worker."""
