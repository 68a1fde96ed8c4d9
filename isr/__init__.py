"""isr package."""
