"""The click commands (thin: they parse flags, build options and call the rooms) and what they share."""
