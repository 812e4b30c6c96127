"""RF scanning behind the wall (equation 5): the scanner model and its pose, fusion into a wall map, detection, the scan pipeline, scanner sources, the live scan in the projection session."""
