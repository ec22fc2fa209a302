"""Q-networks for the neural learner (`qnet`) and lazy Adam (`lazy_adam`)."""
