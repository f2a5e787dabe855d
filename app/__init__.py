"""ppg-viz's app: the command line, and the observers that show a run."""
