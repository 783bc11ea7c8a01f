"""Facial reactions: OpenFace-format frame streams, the EMPATHIC features, event alignment,
the stage-1 dataset format and a simulated participant. Knows nothing of the game's internals:
it sees timelines of reward events."""
