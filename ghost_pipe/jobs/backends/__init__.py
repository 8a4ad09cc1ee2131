"""Executor backends: `local` (in this process) and `ray` (Ray tasks on a cluster; optional extra)."""
