"""The API service: the job store, the bus bridge and the HTTP routes with the dashboard."""
