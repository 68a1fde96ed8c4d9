"""LeRobot v3.0 datasets on disk: layout, repair, the crash-proof writer, reading, editing, and the one boundary to lerobot."""
