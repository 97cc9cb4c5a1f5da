"""Running the node graph: the process launcher and the in-process runner share one description."""
