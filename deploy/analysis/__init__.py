"""After a run, from ground truth: the oracle, the summary and verdict, the report, the figures, the
sampled-data stability analysis."""
