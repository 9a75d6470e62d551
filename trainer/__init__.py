"""Auto-blend trainer: renders with Mitsuba 3, learns per-pixel blend weights, serves them over HTTP."""
