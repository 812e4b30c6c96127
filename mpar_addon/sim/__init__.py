"""The simulated rig: camera frames of the tagged wall lit by the projector, with ground truth."""
