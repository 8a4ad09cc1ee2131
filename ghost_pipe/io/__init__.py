"""On-disk formats: atomic files, streaming-state snapshots, Parquet schemas, PLY, TOML writing, exports."""
