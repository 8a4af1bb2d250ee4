"""Environment actors: the training actor (eq. 1-4 on the agent side) and the greedy evaluation actor."""
