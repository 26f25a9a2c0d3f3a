"""The ``sessions`` dynamic partitions: one partition per recording session."""

from dagster import DynamicPartitionsDefinition

sessions_partitions = DynamicPartitionsDefinition(name="sessions")
