"""The learner service: ingests experience from the bus, updates, publishes versioned weights."""
