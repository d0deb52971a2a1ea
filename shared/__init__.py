"""zenrl's pure core: bus messages, tasks, policies. No I/O, no environment variables, no zenoh."""
