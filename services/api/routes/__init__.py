"""One router per resource: jobs, health, the dashboard page."""
