"""Digital controller of the TVC-EMA rig: PID position loop, DFF compensator, PI current loop."""
