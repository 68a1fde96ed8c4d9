"""The recording session: the 30 Hz tick, its rig, mapping and safety, the raw writer thread, timing, replay."""
