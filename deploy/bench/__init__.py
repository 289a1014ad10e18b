"""Measuring the product: per-stage timings and run pairs (bench), the lockstep protocol's floor, soaks."""
