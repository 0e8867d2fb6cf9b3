"""What the companion estimates beyond the autopilot: its velocity error, seen in the image."""
