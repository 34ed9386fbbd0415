"""The CLI and the scheduler: stages, Ray actors, the journal and the dashboard."""
