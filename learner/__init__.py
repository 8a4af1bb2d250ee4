"""The central learner: weighted replay (eq. 5), DDQN with the weighted loss (eq. 6), weight broadcast."""
