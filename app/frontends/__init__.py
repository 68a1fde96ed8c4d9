"""How people and programs reach the product: the CLI, the recording daemon and its control socket, the TUI, the demo."""
