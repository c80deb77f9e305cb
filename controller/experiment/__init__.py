"""The paper's experiment: the demo that runs it end to end and the report it writes."""
