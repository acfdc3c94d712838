"""The embedded benchmark: SUMO traffic on the real city networks of the eclipse-sumo wheel."""
