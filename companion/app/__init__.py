"""The application: CLI, daemon, reports and the composition root."""
