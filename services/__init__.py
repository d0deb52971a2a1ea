"""zenrl services: thin adapters that wire the pure core in ``shared`` to the bus, disk and HTTP."""
