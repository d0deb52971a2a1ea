"""zenrl on a Ray cluster: Ray places and supervises the processes, zenoh carries the data."""
