"""The empathic application: command line and the wiring between robotaxi, reaction and belief."""
