"""The operator's terminal UI (`isr-teleop tui`), built with Textual on the recording session."""
