"""Dataset and format readers (torch-free)."""
