"""Learning tasks of stage two (crossing, location): sample sets, losses, metrics and model selection of each."""
