"""The KneeNav domain: Dagster-free functions and small dataclasses (numpy in, numpy out)."""
