"""Training: the epoch engine, the trainer, run folders and logs, resume state and distributed runs."""
