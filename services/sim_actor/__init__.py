"""The sim actor: runs a task's env with the current policy and streams experience."""
