"""Training losses of B2-3Dnet and their ground truth: targets, circle losses, the total loss."""
