"""The learned localizer (later issue)."""
