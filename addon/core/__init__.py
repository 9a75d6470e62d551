"""Format and numerics shared by the add-on and the trainer: numpy and the standard library only."""
