"""Queries to answers: collecting query images, the Localizer, and the batch driver with its run files."""
