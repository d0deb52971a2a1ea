"""What several studies share: the learner as the service builds it, the thesis's phases, online
trials, ``zenrl tune``'s grid search, and the CSV/PNG writers."""
