"""Recording a run (run.mcap), reading it back, replaying it through the firmware, its Foxglove layout."""
