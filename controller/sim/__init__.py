"""The plant: the crane simulator, its hydraulic joints and the ground truth it reports."""
