"""Training: augmentation, the data set, targets, the loss and the loop (torch)."""
