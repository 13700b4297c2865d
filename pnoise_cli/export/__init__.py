"""Results out of the database: bundles of Parquet files (`pnoise export`, `pnoise import`)."""
