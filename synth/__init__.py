"""synth: physically based ground-truth multi-view datasets rendered with Mitsuba 3."""
