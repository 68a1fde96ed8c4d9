"""The operator's terminal UI (`isr-teleop tui`), built with Textual: a client of the recording daemon."""
