"""Executor backends: `local` (this machine), `ray` (Ray tasks on a cluster) and `slurm` (each job a Slurm batch
job), the last two optional extras. `registry` names them and is what the CLI and the queue read."""
